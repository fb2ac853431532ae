"""`flexlab export` and `flexlab plot` find the runs where the server records them:
FLEXLAB_DATA_DIR when it is set (the flag still wins), as `flexlab serve` does."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from recorded_runs import RunSpec, write_runs


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_runs(tmp_path_factory.mktemp("cli-runs"), [RunSpec(kp=1.5, kd=0.6)])


def flexlab(args: list[str], cwd: Path, env_dir: Path | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "FLEXLAB_DATA_DIR"}
    if env_dir is not None:
        env["FLEXLAB_DATA_DIR"] = str(env_dir)
    return subprocess.run(
        [sys.executable, "-m", "server.cli", *args],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=120,
        check=False,
    )  # fmt: skip


def test_export_reads_flexlab_data_dir(data_dir: Path, tmp_path: Path) -> None:
    # Run from an empty directory: the old default (./data/runs) holds nothing there.
    out = flexlab(["export", "1", "--format", "csv"], tmp_path, data_dir)
    assert out.returncode == 0, out.stderr
    assert out.stdout == (data_dir / "run-000001" / "samples.csv").read_text()


def test_plot_reads_flexlab_data_dir(data_dir: Path, tmp_path: Path) -> None:
    png = tmp_path / "one.png"
    out = flexlab(["plot", "1", "--out", str(png)], tmp_path, data_dir)
    assert out.returncode == 0, out.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_without_the_variable_the_error_names_the_directory_searched(tmp_path: Path) -> None:
    out = flexlab(["export", "1"], tmp_path, None)
    assert out.returncode != 0
    assert "no recorded run 1 under data/runs" in out.stderr


def test_the_flag_wins_over_the_variable(data_dir: Path, tmp_path: Path) -> None:
    out = flexlab(["export", "1", "--data-dir", str(tmp_path)], tmp_path, data_dir)
    assert out.returncode != 0 and f"under {tmp_path}" in out.stderr
