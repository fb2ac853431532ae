"""The 3D view: beam geometry, BeamScene's drawing and rate, and the viser relay router."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import viser
import websockets
import websockets.exceptions
import websockets.sync.client
from fastapi import FastAPI
from fastapi.testclient import TestClient
from viz_viewers import VISER_PROTOCOL, Viewer, relay_server

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.ring import SampleRing
from controlcore.signals import SampleLayout
from server.viz import (
    BEAM_HEIGHT,
    N_STATIONS,
    TRAIL_SECONDS,
    BeamScene,
    RingRef,
    SceneColumns,
    SceneProcess,
    attach_scene,
    beam_faces,
    beam_vertices,
    relay_limit_of,
    router,
    scene_of,
    strain_colors,
)
from server.viz.controls import EXAGGERATION, STRAIN_RANGE_UE, ViewerPrefs

P = FlexLinkParams.paper()


@pytest.fixture(scope="module")
def scene(model3: FlexLinkModel) -> Iterator[BeamScene]:
    with BeamScene(model3, port=0, max_fps=200.0) as s:
        yield s


def draw(scene: BeamScene, sample: dict[str, float], reference: float = 0.0):
    """Hand a sample to the scene and wait (on its frame condition, not a sleep) until drawn."""
    scene.update(sample, reference)
    t, theta = sample.get("t", 0.0), sample.get("hub_angle", 0.0)
    return scene.wait_for(lambda s: s.t == t and s.hub_angle == theta, timeout=5.0)


def centreline(vertices: np.ndarray) -> np.ndarray:
    """Mean of the four section corners at each station, (N, 3)."""
    return vertices.reshape(-1, 4, 3).mean(axis=1)


# --- pure geometry ------------------------------------------------------------------------------
def test_straight_beam_at_zero_angle_has_its_real_section() -> None:
    r = np.linspace(0, P.beam_length, 11)
    v = beam_vertices(r, np.zeros_like(r), 0.0, width=P.beam_width, thickness=P.beam_thickness)
    corners = v.reshape(-1, 4, 3)
    # Across the beam (y) the section is h = 3.175 mm, vertically (z) b = 25.4 mm.
    np.testing.assert_allclose(np.ptp(corners[:, :, 1], axis=1), P.beam_thickness, rtol=1e-12)
    np.testing.assert_allclose(np.ptp(corners[:, :, 2], axis=1), P.beam_width, rtol=1e-12)
    np.testing.assert_allclose(corners[:, :, 0], np.repeat(r[:, None], 4, axis=1), atol=1e-15)
    np.testing.assert_allclose(corners[:, :, 2].mean(axis=1), BEAM_HEIGHT, atol=1e-15)


def test_positive_angle_turns_counter_clockwise_seen_from_above() -> None:
    r = np.array([0.0, 1.0])
    v = beam_vertices(r, np.zeros(2), math.pi / 2, width=0.02, thickness=0.002)
    tip = centreline(v)[-1]
    # +θ = 90° puts the beam along +y (counter-clockwise from +x, z up).
    np.testing.assert_allclose(tip[:2], [0.0, 1.0], atol=1e-12)


def test_deflection_is_measured_towards_increasing_angle() -> None:
    r = np.array([0.0, 1.0])
    v = beam_vertices(r, np.array([0.0, 0.1]), 0.0, width=0.02, thickness=0.002)
    np.testing.assert_allclose(centreline(v)[-1][:2], [1.0, 0.1], atol=1e-12)


def test_faces_index_every_vertex_and_stay_in_range() -> None:
    f = beam_faces(N_STATIONS)
    assert f.shape == (8 * (N_STATIONS - 1) + 4, 3)
    assert f.min() == 0 and f.max() == 4 * N_STATIONS - 1
    assert set(np.unique(f)) == set(range(4 * N_STATIONS))


def test_strain_colours_diverge_red_for_tension_blue_for_compression() -> None:
    c = strain_colors([300e-6, -300e-6, 0.0, 1.0], scale=300e-6).astype(int)
    red, blue, white, saturated = c
    assert red[0] > 200 and red[2] < 60
    assert blue[2] > 200 and blue[0] < 60
    assert np.all(np.abs(white - 235) <= 1)
    np.testing.assert_array_equal(saturated, red)  # beyond full scale it saturates


# --- the scene ----------------------------------------------------------------------------------
def test_beam_follows_the_hub_angle_and_the_modal_coordinates(
    scene: BeamScene, model3: FlexLinkModel
) -> None:
    q = np.array([0.02, -0.004, 0.001])  # [m]
    theta = 0.7  # [rad]
    snap = draw(scene, {"t": 1.0, "hub_angle": theta, "q_0": q[0], "q_1": q[1], "q_2": q[2]})
    r = np.linspace(0, P.beam_length, N_STATIONS)
    w = model3.deflection(r, q)
    expected = np.column_stack(
        [
            r * math.cos(theta) - w * math.sin(theta),
            r * math.sin(theta) + w * math.cos(theta),
            np.full_like(r, BEAM_HEIGHT),
        ]
    )
    # Vertices are exact in float64 before viser casts them to float32 for the wire.
    np.testing.assert_allclose(centreline(snap.beam_vertices), expected, atol=1e-12)
    assert snap.hub_angle == theta
    # The hub node turns with θ: quaternion about +z.
    np.testing.assert_allclose(
        scene._nodes.hub.wxyz, [math.cos(theta / 2), 0, 0, math.sin(theta / 2)], atol=1e-12
    )


def test_ghost_follows_the_reference_angle(scene: BeamScene) -> None:
    draw(scene, {"t": 2.0, "hub_angle": 0.1}, reference=1.2)
    np.testing.assert_allclose(
        scene._nodes.ghost.wxyz, [math.cos(0.6), 0, 0, math.sin(0.6)], atol=1e-12
    )
    assert scene.snapshot().reference == 1.2


def test_exaggeration_scales_the_drawn_deflection_only(
    scene: BeamScene, model3: FlexLinkModel
) -> None:
    sample = {"t": 3.0, "hub_angle": 0.0, "q_0": 0.01, "q_1": 0.0, "q_2": 0.0}
    tip_1 = draw(scene, sample).tip
    scene.exaggeration = 10.0
    try:
        tip_10 = draw(scene, {**sample, "t": 3.1}).tip
    finally:
        scene.exaggeration = 1.0
    w_tip = float(model3.deflection([P.beam_length], [0.01, 0.0, 0.0])[0])
    assert tip_1[1] == pytest.approx(w_tip, rel=1e-12)
    assert tip_10[1] == pytest.approx(10 * w_tip, rel=1e-12)
    assert tip_10[0] == pytest.approx(P.beam_length)  # the arm's reach is not exaggerated
    for bad in (0.0, -1.0, math.nan, math.inf, 1e9):
        with pytest.raises(ValueError, match="exaggeration"):
            scene.exaggeration = bad
    assert scene.exaggeration == 1.0


def test_gauges_sit_on_the_beam_and_take_their_strain_colour(scene: BeamScene) -> None:
    snap = draw(
        scene,
        {"t": 4.0, "hub_angle": math.pi / 2, "strain_0": 250e-6, "strain_1": -250e-6},
    )
    # At θ = 90° the gauges lie along +y at their distances from the clamp.
    np.testing.assert_allclose(snap.gauge_points[:, 1], P.gauge_positions, atol=1e-6)
    assert snap.gauge_colors[0][0] > 180 > snap.gauge_colors[0][2]  # tension: red
    assert snap.gauge_colors[1][2] > 180 > snap.gauge_colors[1][0]  # compression: blue
    np.testing.assert_array_equal(scene._nodes.gauges.colors, snap.gauge_colors)


def test_trail_grows_while_the_tip_moves_and_fades_out_when_it_stops(scene: BeamScene) -> None:
    t0 = 100.0  # a jump back in time would clear the trail; go forward from all tests above
    for k in range(10):
        snap = draw(scene, {"t": t0 + 0.01 * k, "hub_angle": 0.05 * k})
    assert snap.trail_points >= 10
    # Still tip: no new points; after TRAIL_SECONDS of sample time the trail is gone.
    still = draw(scene, {"t": t0 + 0.2, "hub_angle": 0.45}).trail_points
    assert draw(scene, {"t": t0 + 0.3, "hub_angle": 0.45}).trail_points == still
    gone = draw(scene, {"t": t0 + 0.3 + TRAIL_SECONDS + 0.1, "hub_angle": 0.45})
    assert gone.trail_points <= 1


def test_a_still_beam_sends_nothing_to_the_clients(scene: BeamScene) -> None:
    moved = draw(scene, {"t": 150.0, "hub_angle": 1.0, "q_0": 0.01})
    # Same pose later (and a change far below what anyone could see): nothing goes out.
    still = draw(scene, {"t": 150.5, "hub_angle": 1.0 + 1e-7, "q_0": 0.01})
    assert still.frame > moved.frame
    assert still.frames_sent == moved.frames_sent
    again = draw(scene, {"t": 151.0, "hub_angle": 1.01, "q_0": 0.01})
    assert again.frames_sent == moved.frames_sent + 1


def test_update_never_blocks_and_at_least_30_frames_per_second_are_drawn(
    scene: BeamScene,
) -> None:
    """The server calls update() from its pump thread; it must return at once."""
    n, rate = 200, 100.0  # 2 s of samples at 100 Hz
    durations: list[float] = []
    start_frame = scene.snapshot().frame
    start_sent = scene.snapshot().frames_sent
    t_start = time.perf_counter()
    deadline = t_start
    for k in range(n):
        deadline += 1.0 / rate
        sample = {
            "t": 200.0 + k / rate,
            "hub_angle": 0.5 * math.sin(k / 20),
            "q_0": 0.01 * math.sin(k),
            "q_1": 0.001 * math.cos(3 * k),
            "q_2": 0.0,
            "strain_0": 1e-4 * math.sin(k),
        }
        a = time.perf_counter()
        scene.update(sample, 0.5)
        durations.append(time.perf_counter() - a)
        pause = deadline - time.perf_counter()
        if pause > 0:
            time.sleep(pause)  # pacing the producer at 100 Hz, not synchronisation
    elapsed = time.perf_counter() - t_start
    frames = scene.snapshot().frame - start_frame
    sent = scene.snapshot().frames_sent - start_sent
    # update() only stores the sample: microseconds. 5 ms at the 99th percentile leaves room
    # for a loaded CI machine and is still far below the 33 ms of one 30 Hz frame.
    assert float(np.percentile(durations, 99)) < 5e-3, np.percentile(durations, [50, 99])
    assert frames / elapsed >= 30.0, f"{frames} frames in {elapsed:.2f} s"
    assert sent / elapsed >= 30.0, f"{sent} frames sent in {elapsed:.2f} s"  # a moving beam


def test_set_model_redraws_with_the_new_mode_shapes(scene: BeamScene) -> None:
    two = FlexLinkModel(P, 2)
    three = scene.model
    try:
        scene.set_model(two)
        snap = draw(scene, {"t": 300.0, "hub_angle": 0.0, "q_0": 0.01, "q_1": 0.01, "q_2": 0.5})
        # q_2 is ignored: the 2-mode model has no third shape.
        w_tip = float(two.deflection([P.beam_length], [0.01, 0.01])[0])
        assert snap.tip[1] == pytest.approx(w_tip, rel=1e-12)
    finally:
        scene.set_model(three)


def test_camera_presets_look_down_or_obliquely(scene: BeamScene) -> None:
    top, _ = scene.camera_preset("top")
    oblique, look = scene.camera_preset("oblique")
    assert top[2] > 2.0 and abs(top[0]) < 1e-6
    assert oblique[2] > 0.5 and oblique[0] > look[0]
    with pytest.raises(ValueError, match="preset"):
        scene.camera_preset("side")


def test_close_stops_viser_and_is_idempotent(model3: FlexLinkModel) -> None:
    s = BeamScene(model3, port=0)
    port = s.port
    assert port > 0
    s.close()
    s.close()
    assert not s._thread.is_alive()


# --- the relay ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def relay_client(scene: BeamScene) -> Iterator[TestClient]:
    app = FastAPI()
    app.include_router(router)
    attach_scene(app, scene)
    with TestClient(app) as client:
        yield client


def test_scene_of_reads_the_scene_attach_scene_gave_the_app(scene: BeamScene) -> None:
    app = FastAPI()
    assert scene_of(app) is None
    attach_scene(app, scene, max_relay_clients=7)
    assert scene_of(app) is scene
    assert relay_limit_of(app).max_clients == 7
    attach_scene(app, None)
    assert scene_of(app) is None
    with pytest.raises(ValueError, match="max_relay_clients"):
        attach_scene(app, scene, max_relay_clients=-1)


def test_viser_client_is_served_through_the_console_port(relay_client: TestClient) -> None:
    r = relay_client.get("/viser/")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert '<div id="root">' in r.text
    assert relay_client.get("/viser", follow_redirects=False).status_code == 307
    assert relay_client.get("/viser/no-such-file.js").status_code == 404


def test_viz_state_reports_the_scene(relay_client: TestClient, scene: BeamScene) -> None:
    draw(scene, {"t": 400.0, "hub_angle": 0.3})
    body = relay_client.get("/api/viz").json()
    assert body["hub_angle"] == 0.3
    assert body["port"] == scene.port
    model = relay_client.get("/api/viz/model").json()
    assert len(model["mode_shapes"]["phi"]) == 3
    assert model["gauge_positions_m"] == list(P.gauge_positions)
    assert 1.0 <= model["decoupling_condition_number"] < 1e3


def test_websocket_relay_forwards_the_viser_subprotocol(relay_client: TestClient) -> None:
    protocol = f"viser-v{viser.__version__}"
    with relay_client.websocket_connect("/viser", subprotocols=[protocol]) as ws:
        assert ws.accepted_subprotocol == protocol
        # viser sends its scene as binary frames as soon as a client connects.
        first = ws.receive_bytes()
        assert len(first) > 16


def test_websocket_relay_refuses_a_wrong_version_like_viser_does(
    relay_client: TestClient,
) -> None:
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect):
        with relay_client.websocket_connect("/viser", subprotocols=["viser-v0.0.0"]) as ws:
            # viser closes a mismatched client (code 1002); the relay passes the close on.
            while True:
                ws.receive_bytes()


def test_without_a_scene_the_routes_answer_503() -> None:
    app = FastAPI()
    app.include_router(router)
    with TestClient(app) as client:
        assert client.get("/api/viz").status_code == 503
        assert client.get("/viser/").status_code == 503


def test_update_from_many_threads_is_safe(scene: BeamScene) -> None:
    errors: list[BaseException] = []

    def hammer(offset: float) -> None:
        try:
            for k in range(200):
                scene.update({"t": 500.0 + offset + k * 1e-3, "hub_angle": offset})
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=hammer, args=(i * 0.1,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    # Still drawing afterwards, without an error from any frame.
    assert draw(scene, {"t": 600.0, "hub_angle": 0.25}).hub_angle == 0.25
    assert scene._render_error is None


# --- schema rows --------------------------------------------------------------------------------
def test_show_row_reads_the_row_by_the_schemas_indices(scene: BeamScene) -> None:
    layout = SampleLayout(n_gauges=3, n_modal=3)
    cols = SceneColumns.from_schema(layout)
    row = np.zeros(layout.width)
    row[layout.index["t"]] = 700.0
    row[layout.index["hub_angle"]] = 0.4
    row[layout.index["reference"]] = 0.9
    row[layout.modal_slice] = [0.01, 0.002, 0.0]
    row[layout.strain_slice] = [250e-6, 0.0, math.nan]  # a NaN is drawn as 0, not as a hole
    scene.show_row(row, cols)
    by_row = scene.wait_for(lambda s: s.t == 700.0, timeout=5.0)
    by_name = draw(
        scene,
        {"t": 701.0, "hub_angle": 0.4, "q_0": 0.01, "q_1": 0.002, "q_2": 0.0, "strain_0": 250e-6},
        reference=0.9,
    )
    np.testing.assert_array_equal(by_row.beam_vertices, by_name.beam_vertices)
    np.testing.assert_array_equal(by_row.gauge_colors, by_name.gauge_colors)
    assert by_row.reference == 0.9
    with pytest.raises(ValueError, match="column 'hub_angle'"):

        class NoAngle:
            index = {"t": 0, "reference": 1}
            strain_slice = modal_slice = slice(0, 0)

        SceneColumns.from_schema(NoAngle())


# --- values from viewers ------------------------------------------------------------------------
def test_control_values_are_clamped_and_finite_checked() -> None:
    assert EXAGGERATION.clamp(1e9) == EXAGGERATION.max == 50.0
    assert EXAGGERATION.clamp(-3.0) == EXAGGERATION.min == 1.0
    assert EXAGGERATION.clamp(7.5) == 7.5
    for bad in (math.nan, math.inf, -math.inf, "x", None, 10**400):
        assert EXAGGERATION.clamp(bad, last=4.0) == 4.0
    assert STRAIN_RANGE_UE.clamp(math.nan) == 300.0  # no last value: the default
    prefs = ViewerPrefs().with_exaggeration(math.nan)
    assert prefs == ViewerPrefs() and not prefs.draws_own_beam
    assert ViewerPrefs().with_strain_range_ue(1e6).strain_scale == pytest.approx(2000e-6)


# --- real viewers over a real server ------------------------------------------------------------
RELAY_CAP = 4


def wait_until(pred, timeout_s: float, what: str) -> None:
    """Bounded poll of server-side state that has no event to wait on."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


@pytest.fixture(scope="module")
def live(scene: BeamScene) -> Iterator[tuple[str, FastAPI]]:
    """A real uvicorn server on loopback with the router, the module's scene and a small cap."""
    with relay_server(scene, RELAY_CAP) as served:
        yield served


def test_a_viewers_gui_changes_only_its_own_view_and_values_are_clamped(
    live: tuple[str, FastAPI], scene: BeamScene
) -> None:
    base, _ = live
    wait_until(lambda: scene.viewer_prefs() == {}, 10.0, "earlier viewers released")
    a, b = Viewer(base), Viewer(base)
    try:
        ua, ub = a.gui_uuid("Deflection ×"), b.gui_uuid("Deflection ×")
        assert ua != ub  # each viewer has its own control
        wait_until(lambda: len(scene.viewer_prefs()) >= 2, 10.0, "both viewers registered")
        a.send_gui(ua, 1e9)  # the attack of issue 13 item 6
        assert a.echo(ua)["value"] == 50.0  # clamped, and A is shown what is used
        assert sorted(p.exaggeration for p in scene.viewer_prefs().values()) == [1.0, 50.0]
        a.send_gui(ua, math.nan)
        assert a.echo(ua)["value"] == 50.0  # NaN keeps the last good value
        a.send_gui(ub, 30.0)  # B's control, from A's connection: not A's to change
        a.send_gui(ua, 7.0)
        wait_until(
            lambda: 7.0 in [p.exaggeration for p in scene.viewer_prefs().values()], 10.0, "7×"
        )
        assert sorted(p.exaggeration for p in scene.viewer_prefs().values())[-1] == 7.0
        # The shared beam, what B and everyone else see, is untouched; A draws its own.
        snap = draw(scene, {"t": 800.0, "hub_angle": 0.2, "q_0": 0.01})
        assert snap.exaggeration == 1.0 and snap.own_views == 1
        # A was sent a beam of its own: a mesh named /beam after its first GUI change.
        a.wait_for(lambda m: m["type"] == "MeshMessage" and m.get("name") == "/beam", 5.0)
        assert sum(m.get("name") == "/beam" for m in a.seen if m["type"] == "MeshMessage") == 2
        assert sum(m.get("name") == "/beam" for m in b.seen if m["type"] == "MeshMessage") == 1
    finally:
        a.close()
        b.close()
    wait_until(lambda: scene.viewer_prefs() == {}, 10.0, "viewers released")
    assert scene.snapshot().own_views <= 1  # recounted on the next frame
    assert draw(scene, {"t": 801.0, "hub_angle": 0.3}).own_views == 0


def test_the_relay_refuses_viewers_beyond_its_cap_with_1013_and_frees_their_slots(
    live: tuple[str, FastAPI], scene: BeamScene
) -> None:
    base, app = live
    limit = relay_limit_of(app)
    wait_until(lambda: limit.active == 0, 10.0, "earlier relays closed")
    viewers = [Viewer(base) for _ in range(RELAY_CAP)]
    try:
        for v in viewers:
            v.wait_for(lambda m: True)  # relayed: viser's first messages arrived
        assert limit.active == RELAY_CAP
        # One more: the handshake completes (the browser sees a close with a reason, not a
        # failed upgrade), then the close.
        with (
            websockets.sync.client.connect(
                f"{base}/viser", subprotocols=[websockets.Subprotocol(VISER_PROTOCOL)]
            ) as extra,
            pytest.raises(websockets.exceptions.ConnectionClosed) as closed,
        ):
            assert extra.subprotocol == VISER_PROTOCOL
            extra.recv(timeout=10)
        assert closed.value.rcvd is not None
        assert (closed.value.rcvd.code, closed.value.rcvd.reason) == (1013, "too many clients")
        assert limit.refused >= 1 and limit.active == RELAY_CAP
    finally:
        for v in viewers:
            v.close()
    # Every slot, upstream connection and viser client state is released.
    wait_until(lambda: limit.active == 0, 10.0, "relay slots released")
    wait_until(lambda: len(scene.server.get_clients()) == 0, 10.0, "viser clients released")
    wait_until(lambda: scene.viewer_prefs() == {}, 10.0, "viewer state released")
    again = Viewer(base)
    try:
        again.wait_for(lambda m: True)
        assert limit.active == 1
    finally:
        again.close()


# --- the scene in its own process -----------------------------------------------------------------
def test_a_scene_process_draws_the_newest_ring_row_and_serves_viewers_through_the_relay(
    model3: FlexLinkModel,
) -> None:
    layout = SampleLayout(n_gauges=3, n_modal=3)
    ring = SampleRing(64, layout.width, shared=True)
    try:
        with SceneProcess(
            model3, RingRef.of(ring), SceneColumns.from_schema(layout), rate_hz=100.0
        ) as proc:
            q = np.array([0.02, -0.004, 0.001])
            for k in range(5):  # only the newest row is drawn
                row = np.zeros(layout.width)
                row[layout.index["t"]] = 10.0 + k
                row[layout.index["hub_angle"]] = 0.1 * k
                row[layout.modal_slice] = q
                ring.append(row)
            wait_until(lambda: proc.snapshot().t == 14.0, 20.0, "the child to draw the row")
            snap = proc.snapshot()
            assert snap.hub_angle == pytest.approx(0.4)
            w_tip = float(model3.deflection([P.beam_length], q)[0])
            c, s = math.cos(0.4), math.sin(0.4)
            expected = [c * P.beam_length - s * w_tip, s * P.beam_length + c * w_tip]
            np.testing.assert_allclose(snap.tip[:2], expected, atol=1e-12)
            # The routes serve it like an in-process scene.
            app = FastAPI()
            app.include_router(router)
            attach_scene(app, proc)
            with TestClient(app) as client:
                body = client.get("/api/viz").json()
                assert body["t"] == 14.0 and body["port"] == proc.port
                with client.websocket_connect("/viser", subprotocols=[VISER_PROTOCOL]) as ws:
                    assert len(ws.receive_bytes()) > 16
            two = FlexLinkModel(P, 2)
            proc.set_model(two)
            row[layout.index["t"]] = 20.0
            ring.append(row)
            wait_until(lambda: proc.snapshot().t == 20.0, 20.0, "a frame with the new model")
            w2 = float(two.deflection([P.beam_length], q[:2])[0])
            assert proc.snapshot().tip[1] == pytest.approx(s * P.beam_length + c * w2, abs=1e-12)
        assert not proc.alive
    finally:
        ring.close()  # the owner's close unlinks the segment


def hides_ghost(m: dict) -> bool:
    """viser's message hiding the client-scoped ghost that shadows the shared one."""
    return (
        m["type"] == "SetSceneNodeVisibilityMessage"
        and m["name"] == "/ghost/beam"
        and (m["visible"] is False)
    )


def test_hiding_the_ghost_hides_it_for_that_viewer_only(
    live: tuple[str, FastAPI], scene: BeamScene
) -> None:
    base, _ = live
    wait_until(lambda: scene.viewer_prefs() == {}, 10.0, "earlier tests' viewers released")
    a, b = Viewer(base), Viewer(base)
    try:
        ua = a.gui_uuid("Reference ghost")
        b.gui_uuid("Reference ghost")
        a.send_gui(ua, False)
        # A gets an invisible client-scoped /ghost/beam that shadows the shared ghost.
        a.wait_for(hides_ghost, 10.0)
        draw(scene, {"t": 900.0, "hub_angle": 0.5})  # a frame that B would see too
        b.wait_for(lambda m: m.get("name") == "/hub" and m["type"] == "SetOrientationMessage")
        assert not any(hides_ghost(m) for m in b.seen)
        assert sorted(p.ghost for p in scene.viewer_prefs().values()) == [False, True]
    finally:
        a.close()
        b.close()
    wait_until(lambda: scene.viewer_prefs() == {}, 10.0, "viewers released")


def test_viewers_that_leave_at_once_leave_no_state_behind(
    live: tuple[str, FastAPI], scene: BeamScene
) -> None:
    """Connect and leave before viser finished building the viewer's GUI, many times over."""
    base, _ = live
    wait_until(lambda: scene.viewer_prefs() == {}, 10.0, "earlier viewers released")
    for _ in range(20):
        Viewer(base).close()
    wait_until(lambda: len(scene.server.get_clients()) == 0, 20.0, "viser clients released")
    wait_until(lambda: scene.viewer_prefs() == {}, 20.0, "no view left behind")
