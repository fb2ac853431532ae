"""A client generated from the live OpenAPI by openapi-python-client (as a script writer would
make one) downloads every binary export with its bytes: PNG figures, the zip, MCAP, MAT and
the CSV. With the old empty response schemas the generator dropped those bodies."""

from __future__ import annotations

import importlib
import io
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import httpx
import pytest
from recorded_runs import RunSpec, write_runs
from server_harness import LiveServer, start_server

PACKAGE = "flexlab_generated_client"
# File signatures from each format's own specification, not from our writers.
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ZIP_MAGIC = b"PK\x03\x04"
MCAP_MAGIC = b"\x89MCAP0\r\n"
MAT5_TEXT = b"MATLAB 5.0 MAT-file"


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data_dir = write_runs(
        tmp_path_factory.mktemp("gen-runs"),
        [RunSpec(kp=1.5, kd=0.6), RunSpec(kp=3.0, kd=0.8, operator="bob")],
    )
    server = start_server(data_dir)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def generated(live: LiveServer, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    work = tmp_path_factory.mktemp("gen")
    spec = work / "openapi.json"
    spec.write_text(httpx.get(live.url + "/openapi.json", timeout=10).text)
    tool = Path(sys.executable).with_name("openapi-python-client")
    out = subprocess.run(
        [str(tool), "generate", "--path", str(spec), "--output-path", str(work / PACKAGE),
         "--meta", "none"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    # Every binary response must have been understood (the generator warns and omits otherwise).
    for path in ("plot.png", "compare.png", "export.zip", "data.mcap", "data.mat"):
        assert path not in out.stdout, f"generator omitted {path}:\n{out.stdout}"
    sys.path.insert(0, str(work))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(work))
        for name in [m for m in sys.modules if m.split(".")[0] == PACKAGE]:
            del sys.modules[name]


def _api(package: ModuleType, tag: str, stem: str) -> ModuleType:
    folder = Path(package.__file__).parent / "api" / tag
    (match,) = [p.stem for p in folder.glob(f"{stem}*.py")]
    return importlib.import_module(f"{PACKAGE}.api.{tag}.{match}")


@pytest.mark.parametrize(
    ("tag", "stem", "kwargs", "direct", "magic"),
    [
        ("exports", "read_run_plot", {"run_id": 1}, "/api/runs/1/plot.png", PNG_MAGIC),
        ("exports", "read_runs_compare_png", {"ids": "1,2"}, "/api/runs/compare.png?ids=1,2",
         PNG_MAGIC),
        ("exports", "download_runs_zip", {"ids": "1,2"}, "/api/runs/export.zip?ids=1,2",
         ZIP_MAGIC),
        ("exports", "download_run_mcap", {"run_id": 2}, "/api/runs/2/data.mcap", MCAP_MAGIC),
        ("exports", "download_run_mat", {"run_id": 2}, "/api/runs/2/data.mat", MAT5_TEXT),
    ],
)  # fmt: skip
def test_generated_client_keeps_binary_bodies(
    live: LiveServer,
    generated: ModuleType,
    tag: str,
    stem: str,
    kwargs: dict,
    direct: str,
    magic: bytes,
) -> None:
    client = generated.Client(base_url=live.url, timeout=httpx.Timeout(60.0))
    response = _api(generated, tag, stem).sync_detailed(client=client, **kwargs)
    assert response.status_code == 200
    body = response.parsed.payload.read()  # a generated File, not None
    assert body.startswith(magic) or magic in body[:128]
    # Each body is read back with the format's own reader against the recorded CSV (the
    # files carry their export time, so bytes differ between two requests).
    rows = _csv_rows(live, kwargs.get("run_id", 1))
    if magic is ZIP_MAGIC:
        with zipfile.ZipFile(io.BytesIO(body)) as archive:
            recorded = (live.data_dir / "run-000001" / "samples.csv").read_bytes()
            assert archive.read("run-000001/run-000001.csv").endswith(recorded.partition(b"\n")[2])
    elif magic is MCAP_MAGIC:
        from mcap.reader import make_reader

        n = sum(1 for s, c, m in make_reader(io.BytesIO(body)).iter_messages()
                if c.topic.endswith("samples"))  # fmt: skip
        assert n == rows
    elif magic is MAT5_TEXT:
        from scipy.io import loadmat

        mat = loadmat(io.BytesIO(body))
        assert mat["hub_angle"].size == rows


def _csv_rows(live: LiveServer, run_id: int) -> int:
    text = (live.data_dir / f"run-{run_id:06d}" / "samples.csv").read_text()
    return len(text.strip().splitlines()) - 1


def test_generated_client_reads_the_csv_text(live: LiveServer, generated: ModuleType) -> None:
    client = generated.Client(base_url=live.url, timeout=httpx.Timeout(60.0))
    response = _api(generated, "runs", "download_run_csv").sync_detailed(client=client, run_id=1)
    recorded = (live.data_dir / "run-000001" / "samples.csv").read_text()
    assert response.status_code == 200 and response.content.decode() == recorded
