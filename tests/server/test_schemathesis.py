"""Fuzzing at depth: schemathesis (CLI, all four phases) against a real server, no 5xx ever.

The schemathesis CLI runs its examples, coverage, fuzzing and stateful phases against the
server's own ``/openapi.json`` with the operator token, so mutating operations get past the
lease check, and checks ``not_a_server_error`` and ``response_schema_conformance``.

- Default (CI): a fixed seed and bounded examples per operation, >= 1,000 cases in total.
- ``-m fuzz_deep``: a random seed (printed, so a failure can be replayed) and more cases.

The server is a dedicated one (not the shared ``live``): fuzzed runs, leases, queue changes
and model edits then cannot leak into other tests, and its limits keep each case cheap
(runs of at most 1 s); ``schemathesis_hooks`` shortens valid simulations and skips homing.

The CI run takes about a minute of CPU, so it does not run in front of this module: it starts
in the background as the first server test starts (``tests/server/conftest.py``), niced, with
its own server (its loop unpinned, so it claims no CPU from the other tests' loops), and
``test_fuzz_all_phases`` checks what it found.
"""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from server_harness import LiveServer, lower_priority, start_server

HERE = Path(__file__).parent
SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
CI_SEED = 20261216
CI_EXAMPLES = 3  # per operation and phase; the coverage phase adds its own boundary cases
DEEP_EXAMPLES = 50
MIN_CASES = 1000

# Not fuzzable in a shared server:
# - DELETE /api/lease drops the operator token every later case is sent with (the lease
#   lifecycle has its own tests in test_lease*.py);
# - GET /api/queue is a long poll: a generated wait_s holds a case (and a worker) up to 30 s.
EXCLUDED_OPERATIONS = ("release_lease_api_lease_delete", "read_queue_api_queue_get")

# Nothing is tolerated: any 5xx (a 503 included), schema mismatch or transport error fails
# the run, and so does a non-zero exit of the CLI.


#: Niceness of the background run (its server, loop and CLI): it takes the CPU the other
#: tests leave, which is most of one core (they mostly wait on real servers and slots).
BACKGROUND_NICE = 10


def start_fuzz_server(data_dir: Path, *, nice: int = 0, isolate: bool = True) -> LiveServer:
    return start_server(
        data_dir,
        nice=nice,
        lease_ttl_s="3600",
        simulate_max_duration_s="5",
        run_max_s="1",
        loop_spin_s="0",  # no fuzzed case needs sub-ms timing: the CPU goes to the cases
        loop_isolate_cpu=str(isolate).lower(),
    )


def lease_token(server: LiveServer) -> str:
    r = httpx.post(server.url + "/api/lease", json={"name": "schemathesis"}, timeout=60)
    assert r.status_code == 200, r.text
    return str(r.json()["token"])


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_fuzz_server(tmp_path_factory.mktemp("fuzz"))
    yield server
    code = server.stop()
    assert code == 0, server.tail()


@pytest.fixture(scope="module")
def token(fuzz_server: LiveServer) -> str:
    return lease_token(fuzz_server)


@dataclass
class FuzzRun:
    """What one CLI run printed, how long it took, and its exit code."""

    text: str
    elapsed_s: float
    returncode: int


class BackgroundFuzz:
    """The fixed-seed run, started in a thread of the test process: its own niced server,
    then the CLI against it. ``result()`` waits for it; ``close()`` stops both."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.server: LiveServer | None = None
        self.cli: subprocess.Popen[str] | None = None
        self._run: FuzzRun | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="background-fuzz", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        try:
            # Unpinned: a pinned loop would hold a CPU the other tests' loops then lack.
            self.server = start_fuzz_server(self.root / "data", nice=BACKGROUND_NICE, isolate=False)
            token = lease_token(self.server)
            self._run = _run_cli(
                self.server, token, seed=CI_SEED, examples=CI_EXAMPLES, out=self.root,
                nice=BACKGROUND_NICE, started=self,
            )  # fmt: skip
        except BaseException as exc:  # noqa: BLE001 - handed to the test that checks the run
            self._error = exc

    def result(self, timeout_s: float) -> FuzzRun:
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), f"the fuzz run did not end within {timeout_s} s"
        if self._error is not None:
            raise self._error
        assert self._run is not None
        return self._run

    def close(self) -> int | None:
        """Stop the CLI (if the session ended first) and the server; the server's exit code."""
        if self.cli is not None and self.cli.poll() is None:
            self.cli.kill()
        self._thread.join(60)
        return self.server.stop() if self.server is not None else None


def _run_cli(
    server: LiveServer,
    token: str,
    *,
    seed: int,
    examples: int,
    out: Path,
    nice: int = 0,
    started: BackgroundFuzz | None = None,
) -> FuzzRun:
    """Run the CLI against ``server``; its output is kept in ``out/schemathesis.txt``."""
    cmd = [
        str(SCHEMATHESIS),
        f"--config-file={HERE / 'schemathesis.toml'}",
        "run",
        server.url + "/openapi.json",
        "--phases=examples,coverage,fuzzing,stateful",
        "--checks=not_a_server_error,response_schema_conformance",
        f"--max-examples={examples}",
        f"--seed={seed}",
        "--workers=2",
        # Generous: a loaded machine has answered a simple GET in seconds. A transport
        # timeout is an error, and fails the run like a 5xx.
        "--request-timeout=60",
        "--suppress-health-check=all",
        "--generation-database=none",
        "--no-shrink",
        "--continue-on-failure",
        "--no-color",
        "--output-truncate=false",
        "-H",
        f"Authorization: Bearer {token}",
    ]
    for op in EXCLUDED_OPERATIONS:
        cmd.append(f"--exclude-operation-id={op}")
    env = {
        **os.environ,
        "NO_COLOR": "1",
        "COLUMNS": "200",
        "SCHEMATHESIS_HOOKS": "schemathesis_hooks",
    }
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=out,
        preexec_fn=lower_priority(nice),
    )  # fmt: skip
    if started is not None:
        started.cli = proc
    try:
        text, _ = proc.communicate(timeout=1800)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    elapsed = time.perf_counter() - t0
    (out / "schemathesis.txt").write_text(text)
    return FuzzRun(text, elapsed, proc.returncode)


def _check(run: FuzzRun, *, seed: int) -> None:
    """Check a run found nothing but tolerated cases."""
    text = run.text
    generated = re.search(r"(\d+) generated", text)
    assert generated, text[-5000:]
    cases = int(generated.group(1))
    print(f"schemathesis seed={seed}: {cases} cases in {run.elapsed_s:.1f} s "
          f"(exit {run.returncode})")  # fmt: skip
    assert cases >= MIN_CASES, text[-5000:]
    for phase in ("Examples", "Coverage", "Fuzzing", "Stateful"):
        assert re.search(rf"[✅❌]\s+{phase} \(in", text), f"{phase} phase did not run:\n{text}"
    failures = (
        text.split("FAILURES", 1)[1].split("WARNINGS", 1)[0].split("SUMMARY", 1)[0]
        if "FAILURES" in text
        else ""
    )
    blocks = [b for b in re.split(r"\n_{5,} .+ _{5,}\n", failures)[1:] if b.strip()]
    assert not blocks, f"seed={seed}\n" + "\n".join(blocks)
    # The CLI's own verdict too: it fails on whatever the parse above may not know.
    assert run.returncode == 0, f"seed={seed}: exit {run.returncode}\n" + text[-5000:]


@pytest.mark.timeout(1900)  # waits for the background run (its own 1800 s bound)
def test_fuzz_all_phases(background_fuzz: BackgroundFuzz) -> None:
    """Fixed seed: >= 1,000 cases over all phases; no 5xx, every response matches its schema."""
    _check(background_fuzz.result(timeout_s=1800), seed=CI_SEED)
    server = background_fuzz.server
    assert server is not None and background_fuzz.close() == 0, server.tail()


@pytest.fixture(scope="module")
def deep_only(request: pytest.FixtureRequest) -> None:
    """Skip unless asked for, before the fuzz server is started for nothing (module-scoped
    and first in the test's arguments, so it is set up first)."""
    if "fuzz_deep" not in request.config.getoption("markexpr", ""):
        pytest.skip("minutes long: run with -m fuzz_deep")


@pytest.mark.fuzz_deep
@pytest.mark.timeout(1900)
def test_fuzz_deep(deep_only: None, fuzz_server: LiveServer, token: str, tmp_path: Path) -> None:
    """Random seed (printed for replay with ``--seed``) and many more cases."""
    seed = random.randrange(2**31)
    _check(_run_cli(fuzz_server, token, seed=seed, examples=DEEP_EXAMPLES, out=tmp_path), seed=seed)
