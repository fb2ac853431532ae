"""The live 3D view of the rig (viser), and the FastAPI router that serves it on the console's port.

``BeamScene`` owns a ``viser.ViserServer`` on its own port (viser runs its own thread and asyncio
loop). It draws the motor and hub, the beam as a deforming strip of its real section
(b × h, length L) from w(r, t) = Σ φᵢ(r) qᵢ rotated by the hub angle θ (horizontal plane, +θ
counter-clockwise seen from above, +w towards increasing θ), a translucent ghost beam at the
reference angle, a fading trail of the tip, the strain gauges coloured by their strain, a
deflection-exaggeration control and camera presets.

``BeamScene.update(sample, reference)`` is called by the server from any thread at the stream
rate. It only stores the sample and wakes a render thread, so the caller never waits on viser;
the render thread draws at most ``max_fps`` frames per second, each frame grouped with
``server.atomic()`` and sent with ``server.flush()`` (viser would otherwise hold it up to 17 ms).

``router`` relays viser through the console: ``GET /viser/…`` is proxied to viser's own HTTP
server and ``WS /viser`` (the URL viser's client derives from ``/viser/``) is relayed to viser's
websocket, forwarding the ``viser-v<version>`` subprotocol. ``GET /api/viz`` reports the scene's
state (what the beam looks like now, frame rate), for tests and the console. The router finds
the scene in ``app.state.viz`` (preferred) or in any ``app.state`` value that is a ``BeamScene``
or holds one as an attribute.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
import numpy.typing as npt
import viser
import websockets
import websockets.asyncio.client
import websockets.exceptions
from fastapi import APIRouter, HTTPException, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect, WebSocketState

from controlcore.estimation import GaugeDecoupler
from controlcore.model import FlexLinkModel

__all__ = [
    "BeamScene",
    "SceneSnapshot",
    "beam_vertices",
    "beam_faces",
    "strain_colors",
    "router",
    "find_scene",
    "model_summary",
]

FloatArray = npt.NDArray[np.float64]

#: Stations along the beam; 64 segments resolve the third mode (two nodes) smoothly.
N_STATIONS = 65
#: Height of the beam's mid-plane above the ground grid [m].
BEAM_HEIGHT = 0.12
#: Seconds of tip history drawn as the trail.
TRAIL_SECONDS = 1.5
#: The trail takes a new point once the tip moved this far [m].
_TRAIL_MIN_STEP = 2e-5
#: Changes below these are not sent to the clients (not visible at any sensible zoom).
_STILL_M = 1e-5
_STILL_RAD = 1e-5
#: Default full scale of the gauge colours [-] (300 µε).
DEFAULT_STRAIN_SCALE = 300e-6

_BEAM_COLOR = (40, 100, 215)
_GHOST_COLOR = (255, 140, 0)
_TRAIL_COLOR = np.array([200, 0, 150], dtype=float)
_BACKGROUND = np.array([255, 255, 255], dtype=float)


# --- pure geometry ------------------------------------------------------------------------------
def _section_offsets(width: float, thickness: float) -> FloatArray:
    """The four corners (across-beam y, vertical z) of the rectangular section, CCW."""
    h, b = 0.5 * thickness, 0.5 * width
    return np.array([[-h, -b], [h, -b], [h, b], [-h, b]])


def beam_vertices(
    stations: FloatArray,
    deflection: FloatArray,
    theta: float,
    *,
    width: float,
    thickness: float,
    hub_radius: float = 0.0,
    height: float = BEAM_HEIGHT,
) -> FloatArray:
    """World vertices (4 per station, shape (4·len(stations), 3)) of the deformed beam.

    ``stations`` are distances r from the clamp [m], ``deflection`` w(r) [m] at them (already
    exaggerated if wanted). The clamp sits at ``hub_radius`` from the axis; the beam points along
    (cos θ, sin θ) and w is measured along (−sin θ, cos θ).
    """
    r = np.asarray(stations, dtype=float)
    w = np.asarray(deflection, dtype=float)
    if r.shape != w.shape or r.ndim != 1:
        raise ValueError(
            f"stations and deflection must be equal 1-D arrays, got {r.shape}, {w.shape}"
        )
    corners = _section_offsets(width, thickness)  # (4, 2)
    x_local = np.repeat(hub_radius + r, 4)
    y_local = (w[:, None] + corners[None, :, 0]).reshape(-1)
    z = np.tile(corners[:, 1], r.size) + height
    c, s = math.cos(theta), math.sin(theta)
    out = np.empty((r.size * 4, 3))
    out[:, 0] = c * x_local - s * y_local
    out[:, 1] = s * x_local + c * y_local
    out[:, 2] = z
    return out


def beam_faces(n_stations: int) -> npt.NDArray[np.uint32]:
    """Triangles of the four long faces and the two end caps for ``beam_vertices``."""
    if n_stations < 2:
        raise ValueError(f"need at least 2 stations, got {n_stations}")
    faces: list[tuple[int, int, int]] = []
    for i in range(n_stations - 1):
        for k in range(4):
            a, b = 4 * i + k, 4 * i + (k + 1) % 4
            c, d = a + 4, b + 4
            faces.append((a, c, b))
            faces.append((b, c, d))
    last = 4 * (n_stations - 1)
    faces += [(0, 1, 2), (0, 2, 3), (last, last + 2, last + 1), (last, last + 3, last + 2)]
    return np.array(faces, dtype=np.uint32)


def strain_colors(strains: npt.ArrayLike, scale: float) -> npt.NDArray[np.uint8]:
    """Diverging colours: blue for compression, white at zero, red for tension, saturating at
    ±``scale``."""
    x = np.clip(np.asarray(strains, dtype=float) / max(scale, 1e-12), -1.0, 1.0)
    x = np.nan_to_num(x)
    white = np.array([235.0, 235.0, 235.0])
    red = np.array([215.0, 25.0, 30.0])
    blue = np.array([20.0, 70.0, 220.0])
    t = np.abs(x)[:, None]
    target = np.where(x[:, None] >= 0, red, blue)
    return np.round(white + (target - white) * t).astype(np.uint8)


def _quat_z(angle: float) -> FloatArray:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle`` about +z."""
    return np.array([math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle)])


def _finite(value: Any, default: float = 0.0) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return default
    return v if math.isfinite(v) else default


# --- the scene ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneSnapshot:
    """What the scene shows now (world coordinates, metres, radians)."""

    frame: int  # frames rendered since start
    t: float  # [s] time of the sample drawn
    hub_angle: float  # [rad]
    reference: float  # [rad]
    exaggeration: float  # [-]
    tip: tuple[float, float, float]  # [m] tip centre as drawn
    beam_vertices: FloatArray  # (4·N_STATIONS, 3) as sent to the clients
    gauge_points: FloatArray  # (n_gauges, 3)
    gauge_colors: npt.NDArray[np.uint8]  # (n_gauges, 3)
    trail_points: int  # tip positions in the trail
    fps: float  # frames per second over the last second
    frames_sent: int  # frames that changed something visibly and went to the clients
    updates: int  # update() calls received
    clients: int  # connected viser clients

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame": self.frame,
            "t": self.t,
            "hub_angle": self.hub_angle,
            "reference": self.reference,
            "exaggeration": self.exaggeration,
            "tip": list(self.tip),
            "gauge_points": self.gauge_points.tolist(),
            "gauge_colors": self.gauge_colors.tolist(),
            "trail_points": self.trail_points,
            "fps": self.fps,
            "frames_sent": self.frames_sent,
            "updates": self.updates,
            "clients": self.clients,
        }


class BeamScene:
    """The viser scene of the hub and flexible beam, fed with live samples.

    Parameters
    ----------
    model:
        Gives the mode shapes (``deflection_row``), the beam section and the gauge positions.
    host, port:
        Where viser listens; ``port=0`` picks a free port (read it back from ``.port``).
    max_fps:
        Upper bound on frames drawn per second; samples arriving faster are coalesced.
    """

    def __init__(
        self,
        model: FlexLinkModel,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        max_fps: float = 60.0,
        label: str = "FlexLink Lab",
        verbose: bool = False,
    ) -> None:
        if not max_fps > 0:
            raise ValueError(f"max_fps must be > 0, got {max_fps}")
        self._min_period = 1.0 / max_fps
        self._server = viser.ViserServer(host=host, port=port, label=label, verbose=verbose)
        self._lock = threading.Lock()  # guards the pending sample and the snapshot
        self._frame_cond = threading.Condition(self._lock)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pending: tuple[dict[str, float], float] | None = None
        self._updates = 0
        self._frame = 0
        self._frame_times: deque[float] = deque(maxlen=240)
        self._trail: deque[tuple[float, float, float]] = deque()  # (t, θ, w_tip)
        self._exaggeration = 1.0
        self._strain_scale = DEFAULT_STRAIN_SCALE
        self._last: tuple[dict[str, float], float] = ({}, 0.0)
        self._snapshot: SceneSnapshot | None = None
        self._render_error: BaseException | None = None
        self._sent_key: tuple[Any, ...] | None = None
        self._force_send = True
        self._frames_sent = 0
        self._scene_lock = threading.Lock()  # one thread draws at a time
        self._set_model_geometry(model)
        self._build_scene()
        self._build_gui()
        self._render({}, 0.0)
        self._thread = threading.Thread(target=self._run, name="beam-scene", daemon=True)
        self._thread.start()

    # --- public API -----------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The port viser listens on."""
        return self._server.get_port()

    @property
    def model(self) -> FlexLinkModel:
        """The model whose mode shapes and section are drawn."""
        return self._model

    @property
    def server(self) -> viser.ViserServer:
        return self._server

    @property
    def exaggeration(self) -> float:
        return self._exaggeration

    @exaggeration.setter
    def exaggeration(self, value: float) -> None:
        v = _finite(value, 1.0)
        if not 0 < v <= 1000:
            raise ValueError(f"exaggeration must be in (0, 1000], got {value!r}")
        self._exaggeration = v
        if self._gui_exaggeration.value != v:
            self._gui_exaggeration.value = v
        self._redraw()

    def update(self, sample: Mapping[str, float], reference: float | None = None) -> None:
        """Show ``sample`` (a stream row as a name → value mapping). Returns at once.

        ``reference`` [rad] is the ghost beam's angle; by default the sample's ``reference``.
        Uses ``hub_angle``, ``q_0``.. (modal coordinates [m]), ``strain_0``.., ``t``.
        """
        ref = sample.get("reference", 0.0) if reference is None else reference
        row = {k: _finite(v) for k, v in sample.items() if isinstance(k, str)}
        with self._lock:
            self._pending = (row, _finite(ref))
            self._updates += 1
        self._wake.set()

    def set_model(self, model: FlexLinkModel) -> None:
        """Use another model (e.g. after ``PUT /api/model``): mode shapes, section, gauges.

        The scene nodes stay; only their geometry changes (re-creating them would make every
        client rebuild them, which is slow without a GPU).
        """
        with self._scene_lock:
            n_gauges = self._gauge_r.size
            self._set_model_geometry(model)
            with self._server.atomic():
                self._ghost_mesh.vertices = self._ghost_vertices().astype(np.float32)
                self._clamp.position = (self._hub_radius + 0.03, 0.0, BEAM_HEIGHT)
                if self._gauge_r.size != n_gauges:
                    self._add_gauges()
            self._server.flush()
        self._redraw()

    def snapshot(self) -> SceneSnapshot:
        """The state of the scene as last drawn."""
        with self._lock:
            assert self._snapshot is not None
            return self._snapshot

    def wait_for_frame(self, after: int, timeout: float = 2.0) -> int:
        """Block until a frame numbered above ``after`` is drawn; returns the frame number."""
        deadline = time.monotonic() + timeout
        with self._frame_cond:
            while self._frame <= after:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"no frame after {after} within {timeout} s")
                self._frame_cond.wait(remaining)
            return self._frame

    def wait_for(
        self, predicate: Callable[[SceneSnapshot], bool], timeout: float = 2.0
    ) -> SceneSnapshot:
        """Block until a drawn frame satisfies ``predicate``; returns its snapshot."""
        deadline = time.monotonic() + timeout
        with self._frame_cond:
            while self._snapshot is None or not predicate(self._snapshot):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"no frame satisfied the condition within {timeout} s")
                self._frame_cond.wait(remaining)
            return self._snapshot

    def close(self) -> None:
        """Stop drawing and stop viser. Safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        self._server.stop()

    def __enter__(self) -> BeamScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- construction ---------------------------------------------------------------------
    def _set_model_geometry(self, model: FlexLinkModel) -> None:
        p = model.params
        self._model = model
        self._length = p.beam_length
        self._width = p.beam_width
        self._thickness = p.beam_thickness
        self._hub_radius = p.hub_radius
        self._stations = np.linspace(0.0, p.beam_length, N_STATIONS)
        self._phi = model.deflection_row(self._stations)  # (N, n)
        self._gauge_r = np.asarray(p.gauge_positions, dtype=float)
        self._phi_gauges = model.deflection_row(self._gauge_r)
        self._phi_tip = model.deflection_row([p.beam_length])[0]
        self._faces = beam_faces(N_STATIONS)

    def _build_scene(self) -> None:
        s = self._server
        s.gui.configure_theme(show_share_button=False, show_logo=False, control_width="medium")
        s.scene.set_up_direction("+z")
        # No shadows and no image-based lighting: both cost a lot on machines without a GPU
        # (software WebGL spent ~20 s compiling and prefiltering the environment map at load)
        # and show nothing about the beam. A hemisphere light keeps the shading readable.
        s.scene.configure_default_lights(cast_shadow=False)
        s.scene.configure_environment_map(hdri=None)
        s.scene.add_light_hemisphere(
            "/sky", sky_color=(255, 255, 255), ground_color=(90, 90, 100), intensity=1.2
        )
        position, look_at = self.camera_preset("oblique")
        s.initial_camera.position = position
        s.initial_camera.look_at = look_at
        s.scene.add_grid(
            "/ground", width=3.0, height=3.0, cell_size=0.1, section_size=0.5, plane="xy"
        )
        # Motor body under the hub, the hub, and a clamp block that turns with the hub.
        s.scene.add_cylinder(
            "/motor", radius=0.05, height=0.09, color=(60, 60, 66), position=(0.0, 0.0, 0.045)
        )
        self._hub = s.scene.add_frame("/hub", show_axes=False)
        s.scene.add_cylinder(
            "/hub/disc", radius=0.035, height=0.05, color=(150, 150, 160), position=(0, 0, 0.115)
        )
        self._clamp = s.scene.add_box(
            "/hub/clamp",
            dimensions=(0.06, 0.02, 0.045),
            color=(90, 90, 100),
            position=(self._hub_radius + 0.03, 0.0, BEAM_HEIGHT),
        )
        self._add_protractor()
        self._build_beam_nodes()
        self._trail_handle = s.scene.add_line_segments(
            "/trail",
            points=np.zeros((1, 2, 3)),
            colors=(255, 255, 255),
            thickness=3.0,
            thickness_units="screen",
        )

    def _ghost_vertices(self) -> FloatArray:
        # Drawn 4× thicker than the beam so that it stays visible from above.
        return beam_vertices(
            self._stations,
            np.zeros_like(self._stations),
            0.0,
            width=self._width * 0.98,
            thickness=self._thickness * 4,
            hub_radius=self._hub_radius,
        )

    def _build_beam_nodes(self) -> None:
        s = self._server
        self._ghost = s.scene.add_frame("/ghost", show_axes=False)
        self._ghost_mesh = s.scene.add_mesh_simple(
            "/ghost/beam",
            self._ghost_vertices(),
            self._faces,
            color=_GHOST_COLOR,
            opacity=0.35,
            flat_shading=True,
            side="double",
            cast_shadow=False,
            receive_shadow=False,
        )
        straight = beam_vertices(
            self._stations,
            np.zeros_like(self._stations),
            0.0,
            width=self._width,
            thickness=self._thickness,
            hub_radius=self._hub_radius,
        )
        self._beam = s.scene.add_mesh_simple(
            "/beam",
            straight,
            self._faces,
            color=_BEAM_COLOR,
            flat_shading=True,
            side="double",
            cast_shadow=False,
            receive_shadow=False,
        )
        self._add_gauges()

    def _add_gauges(self) -> None:
        n_g = self._gauge_r.size
        self._gauges = self._server.scene.add_point_cloud(
            "/gauges",
            points=np.zeros((n_g, 3), dtype=np.float32),
            colors=np.full((n_g, 3), 235, dtype=np.uint8),
            point_size=0.035,
            point_shape="circle",
            precision="float32",
            point_shading="flat",
        )

    def _add_protractor(self) -> None:
        """A ring of angle ticks on the ground: every 15°, long ticks and labels every 90°."""
        s = self._server
        radius = self._hub_radius + self._length + 0.12
        segs = []
        for k in range(24):
            a = math.radians(15 * k)
            inner = radius - (0.08 if k % 6 == 0 else 0.035)
            segs.append(
                [
                    [inner * math.cos(a), inner * math.sin(a), 0.002],
                    [radius * math.cos(a), radius * math.sin(a), 0.002],
                ]
            )
        ring = np.linspace(0, 2 * math.pi, 97)
        for a0, a1 in zip(ring[:-1], ring[1:], strict=True):
            segs.append(
                [
                    [radius * math.cos(a0), radius * math.sin(a0), 0.002],
                    [radius * math.cos(a1), radius * math.sin(a1), 0.002],
                ]
            )
        s.scene.add_line_segments(
            "/protractor", points=np.array(segs), colors=(110, 110, 120), thickness=0.006
        )
        for deg in (0, 90, 180, 270):
            a = math.radians(deg)
            s.scene.add_label(
                f"/protractor/label_{deg}",
                f"{deg if deg <= 180 else deg - 360}°",
                position=((radius + 0.1) * math.cos(a), (radius + 0.1) * math.sin(a), 0.01),
                font_screen_scale=1.2,
            )

    def _build_gui(self) -> None:
        gui = self._server.gui
        self._gui_exaggeration = gui.add_slider(
            "Deflection ×",
            min=1.0,
            max=50.0,
            step=1.0,
            initial_value=1.0,
            hint="Exaggerate the beam's deflection (drawing only)",
        )
        self._gui_strain = gui.add_slider(
            "Gauge range µε",
            min=20.0,
            max=2000.0,
            step=10.0,
            initial_value=DEFAULT_STRAIN_SCALE * 1e6,
            hint="Strain at which the gauge markers saturate (red tension, blue compression)",
        )
        self._gui_ghost = gui.add_checkbox("Reference ghost", initial_value=True)
        self._gui_trail = gui.add_checkbox("Tip trail", initial_value=True)
        top = gui.add_button("Top view", icon=viser.Icon.ARROW_DOWN)
        oblique = gui.add_button("Oblique view", icon=viser.Icon.CUBE)

        @self._gui_exaggeration.on_update
        def _(_: Any) -> None:
            self._exaggeration = float(self._gui_exaggeration.value)
            self._redraw()

        @self._gui_strain.on_update
        def _(_: Any) -> None:
            self._strain_scale = float(self._gui_strain.value) * 1e-6
            self._redraw()

        @self._gui_ghost.on_update
        def _(_: Any) -> None:
            self._ghost.visible = bool(self._gui_ghost.value)
            self._server.flush()

        @self._gui_trail.on_update
        def _(_: Any) -> None:
            self._trail_handle.visible = bool(self._gui_trail.value)
            self._server.flush()

        @top.on_click
        def _(event: Any) -> None:
            self._apply_camera(event.client, "top")

        @oblique.on_click
        def _(event: Any) -> None:
            self._apply_camera(event.client, "oblique")

    def camera_preset(self, name: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(position, look_at) of a named preset: ``"top"`` or ``"oblique"``."""
        reach = self._hub_radius + self._length
        if name == "top":
            return (0.0, -0.001, 2.9 * reach), (0.0, 0.0, 0.0)
        if name == "oblique":
            return (1.15 * reach, -1.05 * reach, 0.95 * reach), (0.35 * reach, 0.3 * reach, 0.0)
        raise ValueError(f"unknown camera preset {name!r}; choose 'top' or 'oblique'")

    def _apply_camera(self, client: viser.ClientHandle | None, name: str) -> None:
        position, look_at = self.camera_preset(name)
        clients = [client] if client is not None else list(self._server.get_clients().values())
        for c in clients:
            with c.atomic():
                c.camera.up_direction = (0.0, 0.0, 1.0)
                c.camera.position = position
                c.camera.look_at = look_at
            c.flush()

    # --- drawing --------------------------------------------------------------------------
    def _redraw(self) -> None:
        """Draw the last sample again (after a GUI change)."""
        self._force_send = True
        with self._lock:
            if self._pending is None:
                self._pending = self._last
        self._wake.set()

    def _run(self) -> None:
        next_allowed = 0.0
        while not self._stop.is_set():
            self._wake.wait(timeout=0.5)
            if self._stop.is_set():
                break
            now = time.monotonic()
            if now < next_allowed:
                # Coalesce: wait out the frame budget without spinning; new samples replace
                # the pending one meanwhile.
                self._stop.wait(next_allowed - now)
                continue
            self._wake.clear()
            with self._lock:
                pending, self._pending = self._pending, None
            if pending is None:
                continue
            next_allowed = time.monotonic() + self._min_period
            try:
                self._render(*pending)
            except Exception as exc:  # keep drawing later frames; report the first failure
                if self._render_error is None:
                    self._render_error = exc

    def _modal(self, row: Mapping[str, float], n: int) -> FloatArray:
        q = np.zeros(n)
        for i in range(n):
            q[i] = row.get(f"q_{i}", 0.0)
        return q

    def _render(self, row: dict[str, float], reference: float) -> None:
        with self._scene_lock:
            n = self._phi.shape[1]
            q = self._modal(row, n)
            theta = row.get("hub_angle", 0.0)
            t = row.get("t", 0.0)
            k = self._exaggeration
            w = (self._phi @ q) * k
            vertices = beam_vertices(
                self._stations,
                w,
                theta,
                width=self._width,
                thickness=self._thickness,
                hub_radius=self._hub_radius,
            )
            c, s = math.cos(theta), math.sin(theta)
            arm = self._hub_radius + self._length
            w_tip = float(self._phi_tip @ q)
            tip = (c * arm - s * w_tip * k, s * arm + c * w_tip * k, BEAM_HEIGHT)

            # Gauges sit on the beam's +y face at their stations.
            w_g = (self._phi_gauges @ q) * k
            x_g = self._hub_radius + self._gauge_r
            y_g = w_g + 0.5 * self._thickness + 0.004
            gauge_points = np.column_stack(
                [c * x_g - s * y_g, s * x_g + c * y_g, np.full_like(x_g, BEAM_HEIGHT)]
            ).astype(np.float32)
            strains = [row.get(f"strain_{j}", 0.0) for j in range(self._gauge_r.size)]
            gauge_colors = strain_colors(strains, self._strain_scale)

            # Trail: the last TRAIL_SECONDS of tip positions; restart if time goes back.
            if self._trail and t < self._trail[-1][0]:
                self._trail.clear()
            if not self._trail or (
                t > self._trail[-1][0]
                and abs(theta - self._trail[-1][1]) * arm + abs(w_tip - self._trail[-1][2])
                > _TRAIL_MIN_STEP
            ):
                # Only when the tip moved: a still beam then sends no trail updates at all.
                self._trail.append((t, theta, w_tip))
            while self._trail and self._trail[0][0] < t - TRAIL_SECONDS:
                self._trail.popleft()
            trail_segments, trail_colors = self._trail_geometry(k)

            # A still beam sends nothing: every update makes each client render (~250 ms of
            # frames in viser's client), which costs laptops without a GPU dearly.
            key = (theta, reference, vertices, gauge_colors, len(self._trail))
            if self._force_send or self._visibly_changed(key):
                self._force_send = False
                self._sent_key = key
                self._frames_sent += 1
                with self._server.atomic():
                    self._hub.wxyz = _quat_z(theta)
                    self._ghost.wxyz = _quat_z(reference)
                    self._beam.vertices = vertices.astype(np.float32)
                    self._gauges.points = gauge_points
                    self._gauges.colors = gauge_colors
                    self._trail_handle.points = trail_segments
                    self._trail_handle.colors = trail_colors
                self._server.flush()

            now = time.monotonic()
            with self._frame_cond:
                self._frame += 1
                self._frame_times.append(now)
                recent = [x for x in self._frame_times if x > now - 1.0]
                self._last = (row, reference)
                self._snapshot = SceneSnapshot(
                    frame=self._frame,
                    t=t,
                    hub_angle=theta,
                    reference=reference,
                    exaggeration=k,
                    tip=tip,
                    beam_vertices=vertices,
                    gauge_points=gauge_points.astype(float),
                    gauge_colors=gauge_colors,
                    trail_points=len(self._trail),
                    fps=float(len(recent)),
                    frames_sent=self._frames_sent,
                    updates=self._updates,
                    clients=len(self._server.get_clients()),
                )
                self._frame_cond.notify_all()

    def _visibly_changed(self, key: tuple[Any, ...]) -> bool:
        """Whether the frame differs from the last one sent by more than 0.01 mm / 10 µrad."""
        last = self._sent_key
        if last is None:
            return True
        theta, reference, vertices, colors, trail = key
        return (
            abs(theta - last[0]) > _STILL_RAD
            or abs(reference - last[1]) > _STILL_RAD
            or vertices.shape != last[2].shape
            or float(np.max(np.abs(vertices - last[2]))) > _STILL_M
            or not np.array_equal(colors, last[3])
            or trail != last[4]
        )

    def _trail_geometry(self, k: float) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
        arm = self._hub_radius + self._length
        if len(self._trail) < 2:
            return np.zeros((1, 2, 3), dtype=np.float32), np.full((1, 2, 3), 255, dtype=np.uint8)
        tr = np.array(self._trail)  # (m, 3): t, θ, w_tip
        c, s = np.cos(tr[:, 1]), np.sin(tr[:, 1])
        wk = tr[:, 2] * k
        pts = np.column_stack([c * arm - s * wk, s * arm + c * wk, np.full(len(tr), BEAM_HEIGHT)])
        segments = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
        # Fade from the background colour (oldest) to the trail colour (newest).
        age = np.clip((tr[-1, 0] - tr[:, 0]) / TRAIL_SECONDS, 0.0, 1.0)
        colors = _TRAIL_COLOR[None, :] + (_BACKGROUND - _TRAIL_COLOR)[None, :] * age[:, None] ** 0.7
        seg_colors = np.stack([colors[:-1], colors[1:]], axis=1)
        return segments, np.round(seg_colors).astype(np.uint8)


# --- the FastAPI relay --------------------------------------------------------------------------
router = APIRouter(tags=["3d view"])

_HOP_HEADERS = {
    "connection",
    "keep-alive",
    "transfer-encoding",
    "upgrade",
    "proxy-connection",
    "te",
    "trailer",
    "content-length",
    "server",
    "date",
}


def find_scene(state: Any) -> BeamScene | None:
    """The ``BeamScene`` in an app's state: ``state.viz``, or any value that is one or holds
    one as an attribute."""
    direct = getattr(state, "viz", None)
    if isinstance(direct, BeamScene):
        return direct
    values = list(getattr(state, "_state", {}).values())
    for value in values:
        if isinstance(value, BeamScene):
            return value
    for value in values:
        for attr in ("viz", "scene", "beam_scene", "view"):
            inner = getattr(value, attr, None)
            if isinstance(inner, BeamScene):
                return inner
    return None


def model_summary(model: FlexLinkModel, points: int = 101) -> dict[str, Any]:
    """What the console's model panel shows, from ``model``."""
    p = model.params
    r = np.linspace(0.0, p.beam_length, points)
    phi = model.deflection_row(r).T  # (n_modes, points)
    try:
        cond = float(
            GaugeDecoupler(p, n_modes=min(model.n_modes, len(p.gauge_positions))).condition_number
        )
    except ValueError:
        cond = math.inf
    return {
        **model.describe(),
        "mode_shapes": {"r": r.tolist(), "phi": phi.tolist()},
        "gauge_positions_m": list(p.gauge_positions),
        "decoupling_condition_number": cond if math.isfinite(cond) else None,
        "torque_limit": p.torque_limit,
        "params": p.to_dict(),
    }


def _scene_or_503(state: Any) -> BeamScene:
    scene = find_scene(state)
    if scene is None:
        raise HTTPException(status_code=503, detail="the 3D view is not running")
    return scene


@router.get("/api/viz", summary="State of the 3D view")
def read_viz_state(request: Request) -> dict[str, Any]:
    """What the 3D view draws now: hub and reference angles [rad], tip position [m], frame rate."""
    scene = _scene_or_503(request.app.state)
    out = scene.snapshot().to_dict()
    out["port"] = scene.port
    return out


@router.get("/api/viz/model", summary="Model summary drawn by the 3D view")
def read_viz_model(request: Request) -> dict[str, Any]:
    """Mode shapes φᵢ(r) (normalised φᵢ(L) = ±1), frequencies [rad/s], gauge positions [m] and
    the condition number of the gauge decoupling matrix of the model the 3D view draws."""
    return model_summary(_scene_or_503(request.app.state).model)


@router.get("/viser", include_in_schema=False)
def redirect_viser() -> RedirectResponse:
    return RedirectResponse("/viser/", status_code=307)


@router.get("/viser/{path:path}", include_in_schema=False)
async def proxy_viser_http(path: str, request: Request) -> Response:
    """viser's client (its single-file bundle and any asset), proxied from viser's HTTP server."""
    scene = _scene_or_503(request.app.state)
    url = f"http://127.0.0.1:{scene.port}/{path}"
    headers = {}
    if "accept-encoding" in request.headers:
        headers["accept-encoding"] = request.headers["accept-encoding"]
    try:
        async with (
            httpx.AsyncClient(timeout=10.0) as client,
            client.stream("GET", url, params=request.query_params, headers=headers) as upstream,
        ):
            # Raw bytes: keep viser's own compression and pass its encoding header on.
            body = b"".join([chunk async for chunk in upstream.aiter_raw()])
    except httpx.HTTPError as exc:
        raise HTTPException(status_code=502, detail=f"viser is not answering: {exc}") from exc
    out_headers = {k: v for k, v in upstream.headers.items() if k.lower() not in _HOP_HEADERS}
    out_headers["cache-control"] = "no-cache"
    return Response(content=body, status_code=upstream.status_code, headers=out_headers)


@router.websocket("/viser")
async def relay_viser_websocket(websocket: WebSocket) -> None:
    """Relay viser's websocket, forwarding the ``viser-v<version>`` subprotocol both ways."""
    scene = find_scene(websocket.app.state)
    if scene is None:
        await websocket.close(code=1011, reason="the 3D view is not running")
        return
    offered = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
    try:
        upstream = await websockets.asyncio.client.connect(
            f"ws://127.0.0.1:{scene.port}",
            subprotocols=[websockets.Subprotocol(p) for p in offered] or None,
            max_size=None,
            compression=None,
            open_timeout=5,
            ping_interval=None,
        )
    except (OSError, websockets.exceptions.WebSocketException, TimeoutError):
        await websocket.close(code=1011, reason="viser is not answering")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def browser_to_viser() -> None:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            if data is None:
                data = message.get("text")
            if data is not None:
                await upstream.send(data)

    async def viser_to_browser() -> None:
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)

    tasks = [asyncio.create_task(browser_to_viser()), asyncio.create_task(viser_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(
                asyncio.CancelledError,
                WebSocketDisconnect,
                websockets.exceptions.ConnectionClosed,
                RuntimeError,
            ):
                await task
        await upstream.close()
        if websocket.client_state == WebSocketState.CONNECTED:
            code = upstream.close_code or 1000
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                await websocket.close(code=code if code != 1006 else 1011)
