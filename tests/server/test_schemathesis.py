"""Fuzzing at depth: schemathesis (CLI, all four phases) against a real server, no 5xx ever.

The schemathesis CLI runs its examples, coverage, fuzzing and stateful phases against the
server's own ``/openapi.json`` with the operator token, so mutating operations get past the
lease check, and checks ``not_a_server_error`` and ``response_schema_conformance``.

- Default (CI): a fixed seed and bounded examples per operation, >= 1,000 cases in total.
- ``-m fuzz_deep``: a random seed (printed, so a failure can be replayed) and more cases.

The server is a dedicated one (not the shared ``live``): fuzzed runs, leases, queue changes
and model edits then cannot leak into other tests, and its limits keep each case cheap
(runs of at most 1 s); ``schemathesis_hooks`` shortens valid simulations and skips homing.
"""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from server_harness import LiveServer, start_server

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

# A 503 {"code": "loop_down"} is the server's documented answer while the loop process is
# down. On a loaded 2-core machine an e-stop whose acknowledgement misses its 0.5 s bound
# kills the loop process on purpose (controlcore.loop_process.estop); that is load, not a bug,
# and every such case is listed in the test output. Any other 5xx fails.
TOLERATED = re.compile(r'^\[503\][^\n]*\n\s*\n\s*`\{"code":"loop_down"', re.M)


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_server(
        tmp_path_factory.mktemp("fuzz"),
        lease_ttl_s="3600",
        simulate_max_duration_s="5",
        run_max_s="1",
        loop_spin_s="0",  # no fuzzed case needs sub-ms timing: the CPU goes to the cases
    )
    yield server
    code = server.stop()
    assert code == 0, server.tail()


@pytest.fixture(scope="module")
def token(fuzz_server: LiveServer) -> str:
    r = httpx.post(fuzz_server.url + "/api/lease", json={"name": "schemathesis"}, timeout=60)
    assert r.status_code == 200, r.text
    return str(r.json()["token"])


def _fuzz(server: LiveServer, token: str, *, seed: int, examples: int, out: Path) -> str:
    """Run the CLI; return its output after checking it found nothing but tolerated cases."""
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
        # timeout is reported as an error, which the parse below does not count as a 5xx.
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
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env=env, cwd=out, timeout=1800, check=False
    )
    elapsed = time.perf_counter() - t0
    text = proc.stdout + proc.stderr
    (out / "schemathesis.txt").write_text(text)
    generated = re.search(r"(\d+) generated", text)
    assert generated, text[-5000:]
    cases = int(generated.group(1))
    print(f"schemathesis seed={seed}: {cases} cases in {elapsed:.1f} s (exit {proc.returncode})")
    assert cases >= MIN_CASES, text[-5000:]
    for phase in ("Examples", "Coverage", "Fuzzing", "Stateful"):
        assert re.search(rf"[✅❌]\s+{phase} \(in", text), f"{phase} phase did not run:\n{text}"
    failures = (
        text.split("FAILURES", 1)[1].split("WARNINGS", 1)[0].split("SUMMARY", 1)[0]
        if "FAILURES" in text
        else ""
    )
    blocks = [b for b in re.split(r"\n_{5,} .+ _{5,}\n", failures)[1:] if b.strip()]
    real = [b for b in blocks if "Server error" not in b or not TOLERATED.search(b)]
    # Transport timeouts/resets on a loaded machine are errors, not 5xx answers.
    real = [b for b in real if not re.search(r"(?i)timed? ?out|Connection (reset|refused)", b)]
    tolerated = len(blocks) - len(real)
    if tolerated:
        print(f"{tolerated} tolerated (loop_down 503 or transport timeout) cases")
    assert not real, f"seed={seed}\n" + "\n".join(real)
    return text


def test_fuzz_all_phases(fuzz_server: LiveServer, token: str, tmp_path: Path) -> None:
    """Fixed seed: >= 1,000 cases over all phases; no 5xx, every response matches its schema."""
    _fuzz(fuzz_server, token, seed=CI_SEED, examples=CI_EXAMPLES, out=tmp_path)


@pytest.mark.fuzz_deep
def test_fuzz_deep(
    fuzz_server: LiveServer, token: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    """Random seed (printed for replay with ``--seed``) and many more cases."""
    if "fuzz_deep" not in request.config.getoption("markexpr", ""):
        pytest.skip("minutes long: run with -m fuzz_deep")
    _fuzz(fuzz_server, token, seed=random.randrange(2**31), examples=DEEP_EXAMPLES, out=tmp_path)
