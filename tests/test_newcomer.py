"""The newcomer's path: the README's two commands' underlying steps, in a fresh venv.

`scripts/run` = scripts/setup (venv + `pip install -e .`) then `flexlab serve`; this test does
the same in a brand-new virtual environment outside the repo's .venv, then checks that the
console answers /api/health on the sim rig and that the CLI presets run.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]  # the install: a 900 s bound
#: Where tests/conftest.py keeps the background install it started at collection.
INSTALL_KEY = pytest.StashKey[tuple[Path, "subprocess.Popen[bytes]", Path]]()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _off_the_loop_cpu() -> None:
    """In the installer's child: the CPUs the control loops leave free, lowest priority."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) >= 2:
        os.sched_setaffinity(0, cpus[:-1])  # loops are pinned to the last CPU(s)
    os.nice(19)


def start_install(root: Path) -> tuple[Path, subprocess.Popen[bytes], Path]:
    """Create a venv under ``root`` and ``pip install -e`` the project into it, in the
    background: (venv, the installer process, its log).

    It takes a minute or two, mostly pip unpacking wheels, so the suite starts it at
    collection (tests/conftest.py) and it runs beside the other tests, niced and off the
    control loop's CPU, instead of in front of this module's tests.
    """
    venv, log = root / "venv", root / "install.log"
    script = (
        f'"{sys.executable}" -m venv "{venv}" && "{venv}/bin/python" -m pip install -q '
        f'--disable-pip-version-check -e "{ROOT}"'
    )
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            ["sh", "-c", script], stdout=out, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, preexec_fn=_off_the_loop_cpu,
        )  # fmt: skip
    return venv, proc, log


@pytest.fixture(scope="module")
def fresh_venv(request: pytest.FixtureRequest, tmp_path_factory) -> Path:
    started = request.config.stash.get(INSTALL_KEY, None)
    if started is None:  # this module alone: install now
        started = start_install(tmp_path_factory.mktemp("newcomer"))
    venv, proc, log = started
    code = proc.wait(timeout=900)
    assert code == 0, log.read_text(errors="replace")[-3000:]
    return venv


def test_flexlab_help_lists_every_command(fresh_venv: Path) -> None:
    out = subprocess.run(
        [str(fresh_venv / "bin" / "flexlab"), "--help"], capture_output=True, text=True, check=True
    ).stdout
    for command in ("serve", "simulate", "reproduce", "emulator", "export"):
        assert command in out


def test_console_starts_on_the_sim_rig_and_answers_health(fresh_venv: Path, tmp_path) -> None:
    port = _free_port()
    env = {**os.environ, "FLEXLAB_DATA_DIR": str(tmp_path / "runs"), "FLEXLAB_VISER": "false"}
    proc = subprocess.Popen(
        [str(fresh_venv / "bin" / "flexlab"), "serve", "--port", str(port), "--no-viser"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        health = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health", timeout=2) as r:
                    health = json.loads(r.read())
                    break
            except OSError:
                time.sleep(0.2)  # polling a server that is still starting, bounded by deadline
        assert health is not None, proc.stdout.read() if proc.poll() is not None else "timeout"
        assert health.get("status") == "ok"
        assert health.get("backend") == "sim"
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_cli_preset_writes_metrics_csv_and_png(fresh_venv: Path, tmp_path) -> None:
    result = subprocess.run(
        [str(fresh_venv / "bin" / "flexlab"), "simulate", "--preset", "strain_feedback_step",
         "--quiet", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "strain_feedback_step.json").read_text())
    assert summary["mode_at_end"] == "IDLE"
    assert summary["metrics"]["step_tip_angle"]["settled"] is True
    assert (tmp_path / "strain_feedback_step.png").stat().st_size > 10_000
    header = (tmp_path / "strain_feedback_step.csv").read_text().splitlines()[0]
    assert header.startswith("t [s],hub_angle [rad],hub_rate [rad/s],tip_deflection [m]")


def test_cli_bad_input_exits_2(fresh_venv: Path, tmp_path) -> None:
    spec = tmp_path / "bad.json"
    spec.write_text(json.dumps({"controller": {"name": "strain_feedback", "gains": {"g": -3}}}))
    result = subprocess.run(
        [str(fresh_venv / "bin" / "flexlab"), "simulate", "--spec", str(spec), "--quiet",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 2
    assert "gains.g" in result.stderr
