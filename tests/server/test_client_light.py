"""``server.client`` runs without numpy (issue 15): a script that only talks HTTP needs httpx.

A subprocess blocks numpy and scipy with a meta-path finder, imports the client, and drives the
session's real server through it: signals come back as lists of floats.
"""

from __future__ import annotations

import json
import subprocess
import sys

from server_harness import LECTURER_TOKEN, ROOT, LiveServer

SCRIPT = r"""
import json, sys

class NoNumerics:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("numpy", "scipy"):
            raise ImportError(f"{name} is blocked in this test")
        return None

sys.meta_path.insert(0, NoNumerics())

from server.client import HAS_NUMPY, LabClient

url, token = sys.argv[1], sys.argv[2]
with LabClient(url, token=token) as lab:
    health = lab.health()
    sim = lab.simulate(duration_s=0.2, decimate=10, fields=["t", "hub_angle"],
                       reference={"kind": "step", "amplitude": 0.1})
    frames = list(lab.stream(decimate=5, max_frames=5))
    frame = frames[-1]
    lab.token = None  # the lecturer token is not a lease: nothing to give back
out = {
    "has_numpy": HAS_NUMPY,
    "health": health.status,
    "t": sim.signals["t"],
    "n_hub": len(sim.signals["hub_angle"]),
    "frame_rows": type(frame.samples).__name__,
    "frame_seqs": [s for f in frames for s in f.sample_seqs],
    "hub": frame.column("hub_angle")[:1],
    "numerics_loaded": sorted(m for m in sys.modules if m.split(".")[0] in ("numpy", "scipy")),
}
print(json.dumps(out))
"""


def test_client_works_with_numpy_blocked(live: LiveServer) -> None:
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, live.url, LECTURER_TOKEN],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["has_numpy"] is False and out["numerics_loaded"] == []
    assert out["health"] == "ok"
    # 0.2 s at 1 kHz, every 10th sample: 20 rows, t from 0 in steps of 10 ms.
    # (loop time less its start, in float64: within 1e-12 s of 10 ms)
    assert out["n_hub"] == 20 and out["t"][0] == 0.0 and abs(out["t"][1] - 0.01) < 1e-12
    assert out["frame_rows"] == "list"
    seqs = out["frame_seqs"]
    assert len(seqs) >= 2 and all(b - a == 5 for a, b in zip(seqs, seqs[1:], strict=False))
    assert isinstance(out["hub"][0], float)
