"""Bad input on every endpoint: a 4xx naming the field, never a 500, and the loop keeps running.

All of these are sent *while a run is in progress*; after each the run is still RUNNING with
the same controller and reference, and the loop's sample counter still advances. The server
runs the shipped safety limits: a FAULT fails the test, with its reason.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from server_harness import LiveServer
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

J = {"content-type": "application/json"}

# (method, path, body: dict → JSON, str → raw bytes as JSON, status, field)
CASES: list[tuple[str, str, Any, int, str | None]] = [
    # controller: unknown name, gains out of bounds, wrong types, unknown gain, NaN/inf/1e400
    ("PUT", "/api/controller", {"name": "warp_drive"}, 422, "name"),
    ("PUT", "/api/controller", {"gains": {"kp": 1}}, 422, "name"),
    ("PUT", "/api/controller", {"name": 7}, 422, "name"),
    ("PUT", "/api/controller", {"name": "strain_feedback", "gains": {"kp": -1}}, 422, "gains.kp"),
    ("PUT", "/api/controller", {"name": "strain_feedback", "gains": {"kp": 1e9}}, 422, "gains.kp"),
    ("PUT", "/api/controller", {"name": "joint_pd", "gains": {"kp": "abc"}}, 422, "gains.kp"),
    ("PUT", "/api/controller", {"name": "joint_pd", "gains": {"bogus": 1}}, 422, "gains.bogus"),
    ("PUT", "/api/controller", {"name": "joint_pd", "gains": [1, 2]}, 422, "gains"),
    ("PUT", "/api/controller", '{"name": "joint_pd", "gains": {"kp": NaN}}', 422, "gains.kp"),
    ("PUT", "/api/controller", '{"name": "joint_pd", "gains": {"kp": 1e400}}', 422, "gains.kp"),
    ("PUT", "/api/controller", '{"name": "joint_pd", "gains": {"kd": -Infinity}}', 422, "gains.kd"),
    ("PUT", "/api/controller", '{"name": "joint_pd", "gains": {"kp": 1', 422, "body"),
    ("PUT", "/api/controller", "[]", 422, "body"),
    # live gains
    # live gains of the running open-loop law (amplitude [N m], bounded to ±50)
    ("PATCH", "/api/controller/gains", '{"gains": {"amplitude": NaN}}', 422, "gains.amplitude"),
    (
        "PATCH",
        "/api/controller/gains",
        '{"gains": {"amplitude": 1e400}}',
        422,
        "gains.amplitude",
    ),  # fmt: skip
    ("PATCH", "/api/controller/gains", {"gains": {"amplitude": [1, 2]}}, 422, "gains.amplitude"),
    ("PATCH", "/api/controller/gains", {"gains": {"amplitude": 1e6}}, 422, "gains.amplitude"),
    ("PATCH", "/api/controller/gains", {"gains": {"profile": "loud"}}, 422, "gains.profile"),
    ("PATCH", "/api/controller/gains", {"gains": {"kp": 1.0}}, 422, "gains.kp"),
    ("PATCH", "/api/controller/gains", {"gains": {}}, 422, "gains"),
    ("PATCH", "/api/controller/gains", {"kp": 1.0}, 422, "gains"),
    # reference: unknown kind, out of bounds, missing, NaN, above Nyquist
    ("PUT", "/api/reference", {"kind": "teleport", "amplitude": 1}, 422, "kind"),
    ("PUT", "/api/reference", {"amplitude": 1}, 422, "kind"),
    ("PUT", "/api/reference", {"kind": "step", "amplitude": 100}, 422, "amplitude"),
    ("PUT", "/api/reference", {"kind": "step"}, 422, "amplitude"),
    ("PUT", "/api/reference", {"kind": "step", "amplitude": "big"}, 422, "amplitude"),
    ("PUT", "/api/reference", '{"kind": "step", "amplitude": NaN}', 422, "amplitude"),
    (
        "PUT",
        "/api/reference",
        '{"kind": "sine", "amplitude": 0.1, "frequency_hz": 1e400}',
        422,
        "frequency_hz",
    ),  # fmt: skip
    (
        "PUT",
        "/api/reference",
        {"kind": "sine", "amplitude": 0.1, "frequency_hz": 900.0},
        422,
        "reference",
    ),  # fmt: skip
    ("PUT", "/api/reference", {"kind": "step", "amplitude": 1, "color": "red"}, 422, "color"),
    # run
    ("POST", "/api/run", {"duration_s": -1}, 422, "duration_s"),
    ("POST", "/api/run", {"duration_s": "soon"}, 422, "duration_s"),
    ("POST", "/api/run", '{"duration_s": NaN}', 422, "duration_s"),
    ("POST", "/api/run", '{"duration_s": 1e400}', 422, "duration_s"),
    # model
    ("PUT", "/api/model", {"n_modes": 0}, 422, "n_modes"),
    ("PUT", "/api/model", {"n_modes": 2.5}, 422, "n_modes"),
    ("PUT", "/api/model", {"payload_mass": -1}, 422, "payload_mass"),
    ("PUT", "/api/model", '{"payload_mass": Infinity}', 422, "payload_mass"),
    ("PUT", "/api/model", {"damping_ratios": [0.1, 2.0]}, 422, "damping_ratios.1"),
    ("PUT", "/api/model", {"warp": 1}, 422, "warp"),
    # simulate
    ("POST", "/api/simulate", {"duration_s": 1e6}, 422, "duration_s"),
    ("POST", "/api/simulate", {"duration_s": 5.5}, 422, "duration_s"),  # server cap: 5 s
    ("POST", "/api/simulate", {"decimate": 0}, 422, "decimate"),
    ("POST", "/api/simulate", {"fields": ["t", "warp"]}, 422, "fields.1"),
    ("POST", "/api/simulate", {"controller": {"name": "nope"}}, 422, "controller.name"),
    (
        "POST",
        "/api/simulate",
        {"reference": {"kind": "step", "amplitude": 9}},
        422,
        "reference.amplitude",
    ),  # fmt: skip
    ("POST", "/api/simulate", '{"duration_s": NaN}', 422, "duration_s"),
    # lease
    ("POST", "/api/lease", {"name": ""}, 422, "name"),
    ("POST", "/api/lease", {"name": 5}, 422, "name"),
    ("POST", "/api/lease", {"name": "x" * 65}, 422, "name"),
    # runs
    ("GET", "/api/runs/0", None, 422, "run_id"),
    ("GET", "/api/runs/abc", None, 422, "run_id"),
    ("GET", "/api/runs/999999", None, 404, "run_id"),
    ("GET", "/api/runs/999999/data.csv", None, 404, "run_id"),
    ("GET", "/api/nowhere", None, 404, None),
    ("DELETE", "/api/state", None, 405, None),
]


@pytest.fixture(scope="module")
def running(live: LiveServer) -> Iterator[httpx.Client]:
    """An operator with a run in progress for the whole module: the open-loop law at zero
    torque, so nothing moves and a starved loop cannot kick the beam into a deflection fault."""
    lecturer = {"Authorization": "Bearer lecturer-secret-token"}
    httpx.delete(live.url + "/api/lease", headers=lecturer)
    token = httpx.post(live.url + "/api/lease", json={"name": "bad input"}).json()["token"]
    with httpx.Client(
        base_url=live.url, headers={"Authorization": f"Bearer {token}"}, timeout=20.0
    ) as client:
        client.post("/api/reset")
        hold = {"name": "open_loop", "gains": {"profile": "constant", "amplitude": 0.0}}
        assert client.put("/api/controller", json=hold).status_code == 200
        ref = {"kind": "step", "amplitude": 0.05}
        assert client.put("/api/reference", json=ref).status_code == 200
        assert client.post("/api/run").status_code == 200
        yield client
        client.post("/api/stop")
        client.delete("/api/lease")


@pytest.mark.parametrize(("method", "path", "body", "status", "field"), CASES)
def test_bad_input_is_refused_with_its_field(
    running: httpx.Client, method: str, path: str, body: Any, status: int, field: str | None
) -> None:
    before = running.get("/api/state").json()
    assert before["mode"] == "RUNNING", before["reason"]
    if isinstance(body, str):
        r = running.request(method, path, content=body.encode(), headers=J)
    elif body is None:
        r = running.request(method, path)
    else:
        r = running.request(method, path, json=body)
    assert r.status_code == status, r.text
    err = r.json()
    assert set(err) >= {"code", "message", "field"}
    if field is not None:
        assert err["field"] == field, err
    after = running.get("/api/state").json()
    assert after["mode"] == "RUNNING", after["reason"]
    _assert_cycling(running, before["sample_seq"])
    assert after["controller"] == before["controller"]
    assert after["reference"] == before["reference"]


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [("POST", "/api/run", {"duration_s": 1.0}), ("PUT", "/api/model", {"n_modes": 4})],
)
def test_valid_but_not_while_running_is_409(
    running: httpx.Client, method: str, path: str, body: dict[str, Any]
) -> None:
    """A second run, or a model change, while a run is going: 409, and the run goes on."""
    state = running.get("/api/state").json()
    assert state["mode"] == "RUNNING", state["reason"]
    r = running.request(method, path, json=body)
    assert r.status_code == 409, r.text
    assert r.json()["code"] == "conflict"
    _assert_still_running(running)


def test_oversized_bodies_get_413(running: httpx.Client) -> None:
    """Declared or chunked, a body over the limit (64 KiB) is refused before it is parsed."""
    times = list(range(20_000))
    big = {"kind": "sampled", "times": times, "values": times}
    r = running.put("/api/reference", json=big)
    assert r.status_code == 413 and r.json()["code"] == "too_large"

    def chunks() -> Iterator[bytes]:
        yield b'{"kind": "sampled", "times": ['
        for _ in range(2000):
            yield b"0.0," * 50
        yield b"0.0]}"

    r = running.put("/api/reference", content=chunks(), headers=J)
    assert r.status_code == 413
    _assert_still_running(running)


def test_mutations_need_the_lease(live: LiveServer, running: httpx.Client) -> None:
    """Without a token 401, with a wrong one 403 — naming the holder; reads need none."""
    anon = httpx.Client(base_url=live.url, timeout=10.0)
    for method, path, body in [
        ("PUT", "/api/controller", {"name": "joint_pd"}),
        ("PATCH", "/api/controller/gains", {"gains": {"kp": 1.0}}),
        ("PUT", "/api/reference", {"kind": "step", "amplitude": 0.1}),
        ("POST", "/api/run", None),
        ("POST", "/api/stop", None),
        ("POST", "/api/reset", None),
        ("PUT", "/api/model", {"n_modes": 3}),
    ]:
        r = anon.request(method, path, json=body)
        assert r.status_code == 401, (path, r.text)
        assert r.json()["holder"] == "bad input"
        r = anon.request(method, path, json=body, headers={"Authorization": "Bearer nope"})
        assert r.status_code == 403, (path, r.text)
        assert "bad input" in r.json()["message"]
    for path in ("/api/state", "/api/controller", "/api/reference", "/api/model", "/api/runs"):
        assert anon.get(path).status_code == 200
    _assert_still_running(running)
    anon.close()


def test_stream_refuses_bad_decimation(live: LiveServer) -> None:
    with pytest.raises(InvalidStatus):
        with connect(live.ws_url + "?decimate=0"):
            pass
    time.sleep(0.05)  # the refusal is logged, nothing else happens
    assert httpx.get(live.url + "/api/health").status_code == 200


def _assert_still_running(client: httpx.Client) -> None:
    state = client.get("/api/state").json()
    assert state["mode"] == "RUNNING", state["reason"]


def _assert_cycling(client: httpx.Client, seq: int, timeout: float = 2.0) -> None:
    """The loop's sample counter moves past ``seq`` (it may stall briefly on a busy host)."""
    deadline = time.monotonic() + timeout
    while client.get("/api/state").json()["sample_seq"] <= seq:
        assert time.monotonic() < deadline, "the loop stopped producing samples"
        time.sleep(0.01)
