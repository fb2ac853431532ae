"""The viser scene of the hub and the flexible beam, fed with live samples.

``BeamScene`` owns a ``viser.ViserServer`` on its own port (viser runs its own thread and asyncio
loop). It draws the motor and hub, the beam (``geometry.BeamGeometry``), a translucent ghost at
the reference angle, a fading trail of the tip, the strain gauges coloured by their strain and
an angle ring on the ground.

Samples come in through ``show_row(row, columns)`` (a ring row and the schema's precomputed
``SceneColumns``) or ``update(mapping)``, from any thread. Both only store the sample and wake
the render thread, so the caller never waits on viser; the render thread draws at most
``max_fps`` frames per second, each grouped with ``atomic()`` and sent with ``flush()`` (viser
would otherwise hold it up to 17 ms), and sends nothing while the beam is still.

Every viewer has its own controls (viser's client-scoped GUI): exaggeration, gauge range, ghost,
trail and camera presets. A viewer at the default settings sees the shared nodes, encoded once
per frame into viser's broadcast buffer; a viewer who changed the exaggeration or the gauge range
gets client-scoped copies of the beam, gauges and trail that shadow the shared ones for that
viewer only. Values from a client are clamped and finite-checked (``controls``) before use.

Replay (``server.replay`` drives it): ``show_shared(sample)`` makes every viewer see a recorded
sample instead of the live rig (the lecturer's show-to-everyone; ``None`` goes back to live),
and ``show_view(tag, sample)`` does it for one viewer only. A viewer is known by its *view tag*:
the console's relay (``relay.VIEW_HEADER``) puts the page's tag on the upstream websocket, and
the scene reads it from viser's connection when the client connects. A viewer showing its own
sample (a replay, or the live rig while everyone else sees the lecturer's replay) gets
client-scoped copies of the hub and ghost frames, the beam, gauges and trail, which shadow the
shared ones for that viewer only (viser draws a client's variant of a node over the shared one).
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import viser

from controlcore.model import FlexLinkModel

from .columns import SceneColumns, SceneInput
from .controls import EXAGGERATION, STRAIN_RANGE_UE, ControlSpec, ViewerPrefs
from .geometry import BEAM_HEIGHT, BeamGeometry, BeamPose, TipTrail, quat_z
from .nodes import add_beam, add_gauges, add_rig, add_trail, ghost_vertices

__all__ = ["BeamScene", "SceneSnapshot", "VIEW_HEADER", "VIEW_TAG_RE", "LIVE"]

FloatArray = npt.NDArray[np.float64]

#: Changes below these are not sent to the clients (not visible at any sensible zoom).
_STILL_M = 1e-5
_STILL_RAD = 1e-5
#: Server-side exaggeration (set by code, not by viewers) is allowed up to this [-].
_MAX_SHARED_EXAGGERATION = 1000.0
#: What a view tag looks like (the console makes 32 random hex digits).
VIEW_TAG_RE = re.compile(r"^[A-Za-z0-9_-]{16,64}$")
#: The header the relay puts on its upstream websocket to name the page's view tag.
VIEW_HEADER = "X-Flexlab-View"
#: ``show_view(tag, LIVE)``: this viewer sees the live rig even while a replay is shown to all.
LIVE = "live"


@dataclass(frozen=True)
class SceneSnapshot:
    """What the shared scene shows now (world coordinates, metres, radians)."""

    frame: int  # frames rendered since start
    t: float  # [s] time of the sample drawn
    hub_angle: float  # [rad]
    reference: float  # [rad]
    exaggeration: float  # [-] of the shared beam
    tip: tuple[float, float, float]  # [m] tip centre as drawn
    beam_vertices: FloatArray  # (4·N_STATIONS, 3) as sent to the clients
    gauge_points: FloatArray  # (n_gauges, 3)
    gauge_colors: npt.NDArray[np.uint8]  # (n_gauges, 3)
    trail_points: int  # tip positions in the trail
    fps: float  # frames per second over the last second
    frames_sent: int  # frames that changed something visibly and went to the clients
    updates: int  # samples received
    clients: int  # connected viser clients
    own_views: int  # clients drawing their own beam (changed exaggeration or gauge range)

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
            "own_views": self.own_views,
        }


@dataclass
class _ClientView:
    """One viewer: its settings, its GUI, and its client-scoped nodes while it needs them."""

    client: viser.ClientHandle
    prefs: ViewerPrefs = field(default_factory=ViewerPrefs)
    dirty: bool = True  # settings changed since its nodes were last drawn
    beam: Any = None
    gauges: Any = None
    trail: Any = None
    ghost_hidden: Any = None
    tag: str | None = None  # the page's view tag (from the relay), if any
    own: SceneInput | str | None = None  # a replay sample, LIVE, or None: the shared scene
    hub: Any = None  # client-scoped hub and ghost frames while it shows its own sample
    ghost: Any = None
    own_trail: TipTrail = field(default_factory=TipTrail)
    shown: dict[str, Any] | None = None  # what its own nodes show (t, angles, tip)


class BeamScene:
    """The 3D view. See the module docstring.

    Parameters
    ----------
    model:
        Gives the mode shapes, the beam section and the gauge positions.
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
        self._lock = threading.Lock()  # guards the pending sample, the views and the snapshot
        self._frame_cond = threading.Condition(self._lock)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pending: SceneInput | None = None
        self._last = SceneInput()
        self._updates = 0
        self._frame = 0
        self._frame_times: deque[float] = deque(maxlen=240)
        self._trail = TipTrail()
        self._exaggeration = EXAGGERATION.default
        self._views: dict[int, _ClientView] = {}
        self._gone: set[int] = set()  # clients that left before their view was registered
        self._snapshot: SceneSnapshot | None = None
        self._render_error: BaseException | None = None
        self._sent_key: tuple[Any, ...] | None = None
        self._force_send = True
        self._frames_sent = 0
        self._shared: SceneInput | None = None  # a replay every viewer sees, or None: live
        self._live = SceneInput()  # the newest live sample
        self._tag_own: dict[str, SceneInput | str] = {}  # own samples by view tag
        self._scene_lock = threading.Lock()  # one thread draws at a time
        self._geo = BeamGeometry(model)
        self._nodes = add_rig(self._server, self._geo, self.camera_preset("oblique"))
        self._server.on_client_connect(self._add_viewer)
        self._server.on_client_disconnect(self._remove_viewer)
        self._render(SceneInput())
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
        return self._geo.model

    @property
    def server(self) -> viser.ViserServer:
        return self._server

    @property
    def exaggeration(self) -> float:
        """[-] exaggeration of the shared beam (what viewers at the defaults see)."""
        return self._exaggeration

    @exaggeration.setter
    def exaggeration(self, value: float) -> None:
        v = float(value)
        if not (math.isfinite(v) and 0 < v <= _MAX_SHARED_EXAGGERATION):
            raise ValueError(
                f"exaggeration must be in (0, {_MAX_SHARED_EXAGGERATION:g}], got {value!r}"
            )
        self._exaggeration = v
        self._redraw()

    def show_row(self, row: npt.ArrayLike, columns: SceneColumns) -> None:
        """Show a ring row; ``columns`` from ``SceneColumns.from_schema(schema)``, made once.
        Returns at once."""
        self._submit(SceneInput.from_row(row, columns))

    def update(self, sample: Mapping[str, float], reference: float | None = None) -> None:
        """Show ``sample`` (name → value: ``t``, ``hub_angle``, ``q_0``.. [m],
        ``strain_0``..); ``reference`` [rad] is the ghost's angle, by default the sample's
        ``reference``. Returns at once."""
        self._submit(SceneInput.from_mapping(sample, reference))

    def set_model(self, model: FlexLinkModel) -> None:
        """Use another model (e.g. after ``PUT /api/model``): mode shapes, section, gauges.

        The scene nodes stay; only their geometry changes (re-creating them would make every
        client rebuild them, which is slow without a GPU).
        """
        with self._scene_lock:
            n_gauges = self._geo.n_gauges
            self._geo = BeamGeometry(model)
            with self._server.atomic():
                self._nodes.ghost_mesh.vertices = ghost_vertices(self._geo).astype(np.float32)
                self._nodes.clamp.position = (self._geo.hub_radius + 0.03, 0.0, BEAM_HEIGHT)
                if self._geo.n_gauges != n_gauges:
                    self._nodes.gauges = add_gauges(self._server.scene, self._geo)
            self._server.flush()
            with self._lock:
                views = list(self._views.values())
            for view in views:
                self._drop_own_nodes(view)  # rebuilt with the new geometry on the next frame
                view.dirty = True
        self._redraw()

    def snapshot(self) -> SceneSnapshot:
        """The state of the shared scene as last drawn."""
        with self._lock:
            assert self._snapshot is not None
            return self._snapshot

    def viewer_prefs(self) -> dict[int, ViewerPrefs]:
        """Each connected viewer's settings, by viser client id."""
        with self._lock:
            return {cid: v.prefs for cid, v in self._views.items()}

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

    def camera_preset(self, name: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(position, look_at) of a named preset: ``"top"`` or ``"oblique"``."""
        reach = self._geo.arm
        if name == "top":
            return (0.0, -0.001, 2.9 * reach), (0.0, 0.0, 0.0)
        if name == "oblique":
            return (1.15 * reach, -1.05 * reach, 0.95 * reach), (0.35 * reach, 0.3 * reach, 0.0)
        raise ValueError(f"unknown camera preset {name!r}; choose 'top' or 'oblique'")

    # --- replay -----------------------------------------------------------------------------
    def show_shared(self, sample: Mapping[str, float] | SceneInput | None) -> None:
        """Every viewer (but those showing their own sample) sees ``sample`` (a recorded row,
        name → value as in ``update``) instead of the live rig; ``None``: live again."""
        shared = None if sample is None else _as_input(sample)
        with self._lock:
            if (shared is None) != (self._shared is None):  # live ↔ replay: a fresh trail
                self._trail = TipTrail()
                self._force_send = True
            self._shared = shared
            self._pending = shared if shared is not None else self._live
            for view in self._views.values():
                if view.own == LIVE:
                    view.dirty = True
        self._wake.set()

    @property
    def shows_shared(self) -> bool:
        """Whether the shared scene shows a replay now."""
        return self._shared is not None

    def view_tags(self) -> set[str]:
        """The view tags of the connected viewers."""
        with self._lock:
            return {v.tag for v in self._views.values() if v.tag is not None}

    def show_view(self, tag: str, sample: Mapping[str, float] | SceneInput | str | None) -> bool:
        """The viewer(s) tagged ``tag`` see ``sample`` (a recorded row), ``LIVE`` (the live rig
        even during a shared replay) or, with ``None``, the shared scene again. False when no
        connected viewer has that tag."""
        own: SceneInput | str | None
        if sample is None or sample == LIVE:
            own = sample  # type: ignore[assignment]
        else:
            own = _as_input(sample)  # type: ignore[arg-type]
        found = False
        with self._lock:
            for view in self._views.values():
                if view.tag == tag:
                    found = True
                    view.own = own
                    view.dirty = True
            if found:
                if own is None:
                    self._tag_own.pop(tag, None)
                else:
                    self._tag_own[tag] = own
                if self._pending is None:
                    self._pending = self._shared if self._shared is not None else self._live
        if found:
            self._wake.set()
        return found

    def view_snapshot(self, tag: str) -> dict[str, Any] | None:
        """What the viewer tagged ``tag`` sees: ``source`` (``shared``, ``replay``, ``live``),
        time [s], hub and reference angles [rad] and the tip [m] as drawn for it."""
        with self._lock:
            view = next((v for v in self._views.values() if v.tag == tag), None)
            if view is None:
                return None
            own, shown, prefs = view.own, view.shown, view.prefs
        if own is not None and shown is not None:
            source = "live" if own == LIVE else "replay"
            return {"source": source, **shown, "pending": view.dirty}
        snap = self.snapshot()
        return {
            "source": "shared",
            "shared_replay": self._shared is not None,
            "t": snap.t,
            "hub_angle": snap.hub_angle,
            "reference": snap.reference,
            "tip": list(snap.tip),
            "exaggeration": snap.exaggeration if not prefs.draws_own_beam else prefs.exaggeration,
            "pending": own is not None,
        }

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

    # --- the shared scene -----------------------------------------------------------------
    # --- each viewer's own controls -------------------------------------------------------
    def _add_viewer(self, client: viser.ClientHandle) -> None:
        """Per-client GUI (viser calls this in its thread pool for every new connection)."""
        view = _ClientView(client, tag=self._view_tag(client.client_id))
        gui = client.gui

        def slider(spec: ControlSpec) -> Any:
            return gui.add_slider(
                spec.label,
                min=spec.min,
                max=spec.max,
                step=spec.step,
                initial_value=spec.default,
                hint=spec.hint,
            )

        exaggeration = slider(EXAGGERATION)
        strain = slider(STRAIN_RANGE_UE)
        ghost = gui.add_checkbox("Reference ghost", initial_value=True)
        trail = gui.add_checkbox("Tip trail", initial_value=True)
        top = gui.add_button("Top view", icon=viser.Icon.ARROW_DOWN)
        oblique = gui.add_button("Oblique view", icon=viser.Icon.CUBE)

        def numeric(handle: Any, shown: float, accepted: float) -> None:
            if accepted != shown:  # NaN, ±inf or out of range: show the client what is used
                handle.value = accepted

        def read_controls(_: Any = None) -> None:
            # Every control read back and checked at each change (cheap, and an update that
            # arrived before the callbacks were attached is picked up by the call below).
            prefs = view.prefs.with_exaggeration(exaggeration.value).with_strain_range_ue(
                strain.value
            )
            view.prefs = replace(prefs, ghost=bool(ghost.value), trail=bool(trail.value))
            numeric(exaggeration, exaggeration.value, view.prefs.exaggeration)
            numeric(strain, strain.value, view.prefs.strain_range_ue)
            self._view_changed(view)

        for handle in (exaggeration, strain, ghost, trail):
            handle.on_update(read_controls)

        @top.on_click
        def _(_: Any) -> None:
            self._apply_camera(client, "top")

        @oblique.on_click
        def _(_: Any) -> None:
            self._apply_camera(client, "oblique")

        read_controls()
        with self._lock:
            if client.client_id in self._gone:  # it left while its GUI was being built
                self._gone.discard(client.client_id)
                return
            if view.tag is not None:
                view.own = self._tag_own.get(view.tag)
            self._views[client.client_id] = view

    def _view_tag(self, client_id: int) -> str | None:
        """The view tag the relay put on this client's upstream websocket, if any.

        viser keeps each client's ``websockets`` connection (with its opening request) in its
        websocket server's ``_live_connections``; there is no public accessor in viser 1.1.1,
        so a viser without it gives no tag (per-viewer replay is then refused, never wrong).
        """
        try:
            conn = self._server._websock_server._live_connections.get(client_id)
            tag = conn.request.headers.get(VIEW_HEADER) if conn is not None else None
        except AttributeError:
            return None
        return tag if isinstance(tag, str) and VIEW_TAG_RE.match(tag) else None

    def _remove_viewer(self, client: viser.ClientHandle) -> None:
        # Its client-scoped nodes and GUI went with the connection; drop the bookkeeping.
        # viser runs both callbacks in its thread pool: a viewer that leaves at once can be
        # removed before it was added.
        with self._lock:
            view = self._views.pop(client.client_id, None)
            if view is None:
                self._gone.add(client.client_id)
            elif view.tag is not None and not any(v.tag == view.tag for v in self._views.values()):
                self._tag_own.pop(view.tag, None)

    def _view_changed(self, view: _ClientView) -> None:
        view.dirty = True
        self._redraw()

    def _apply_camera(self, client: viser.ClientHandle, name: str) -> None:
        position, look_at = self.camera_preset(name)
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = position
            client.camera.look_at = look_at
        client.flush()

    def _drop_own_nodes(self, view: _ClientView) -> None:
        for name in ("beam", "gauges", "trail", "ghost_hidden", "hub", "ghost"):
            handle = getattr(view, name)
            if handle is not None:
                handle.remove()
                setattr(view, name, None)

    def _draw_view(self, view: _ClientView, sample: SceneInput) -> None:
        """Bring one viewer's client-scoped nodes in line with its settings and draw them."""
        prefs, scene = view.prefs, view.client.scene
        # Its own sample: a replay, or the live rig while the shared scene shows a replay.
        mine = view.own
        if mine == LIVE:
            mine = self._live if self._shared is not None else None
        separate = isinstance(mine, SceneInput)
        if separate:
            sample = mine
            view.own_trail.add(sample.t, sample.theta, self._w_tip(sample), self._geo.arm)
        own = prefs.draws_own_beam or separate
        with view.client.atomic():
            if separate and view.hub is None:
                view.hub = scene.add_frame("/hub", show_axes=False)
                view.ghost = scene.add_frame("/ghost", show_axes=False)
            elif not separate and view.hub is not None:
                view.hub.remove()
                view.ghost.remove()
                view.hub = view.ghost = None
            if separate:
                view.hub.wxyz = quat_z(sample.theta)
                view.ghost.wxyz = quat_z(sample.reference)
            if prefs.ghost == (view.ghost_hidden is not None):
                if prefs.ghost:
                    view.ghost_hidden.remove()
                    view.ghost_hidden = None
                else:  # an invisible client-scoped variant shadows the shared ghost
                    view.ghost_hidden = scene.add_mesh_simple(
                        "/ghost/beam", ghost_vertices(self._geo), self._geo.faces, visible=False
                    )
            if own and view.beam is None:
                view.beam = add_beam(scene, self._geo)
                view.gauges = add_gauges(scene, self._geo)
            elif not own and view.beam is not None:
                view.beam.remove()
                view.gauges.remove()
                view.beam = view.gauges = None
            wants_trail_node = own or not prefs.trail
            if wants_trail_node and view.trail is None:
                view.trail = add_trail(scene, visible=prefs.trail)
            elif not wants_trail_node and view.trail is not None:
                view.trail.remove()
                view.trail = None
            if view.trail is not None:
                view.trail.visible = prefs.trail
            if own:
                pose = self._pose(sample, prefs.exaggeration, prefs.strain_scale)
                view.beam.vertices = pose.vertices.astype(np.float32)
                view.gauges.points = pose.gauge_points
                view.gauges.colors = pose.gauge_colors
                if prefs.trail:
                    trail = view.own_trail if separate else self._trail
                    view.trail.points, view.trail.colors = trail.segments(
                        self._geo.arm, prefs.exaggeration
                    )
        view.client.flush()
        if separate:
            pose = self._pose(sample, prefs.exaggeration, prefs.strain_scale)
            view.shown = {
                "t": sample.t,
                "hub_angle": sample.theta,
                "reference": sample.reference,
                "tip": list(pose.tip),
                "exaggeration": prefs.exaggeration,
            }
        else:
            view.shown = None
        view.dirty = False

    # --- drawing --------------------------------------------------------------------------
    def _submit(self, sample: SceneInput) -> None:
        with self._lock:
            self._live = sample
            self._updates += 1
            if self._shared is None:
                self._pending = sample
            else:  # everyone sees the replay; only viewers who went back to live see this
                live_views = [v for v in self._views.values() if v.own == LIVE]
                if not live_views:
                    return
                for v in live_views:
                    v.dirty = True
                if self._pending is None:
                    self._pending = self._shared
        self._wake.set()

    def _redraw(self) -> None:
        """Draw the last sample again (after a settings change)."""
        self._force_send = True
        with self._lock:
            if self._pending is None:
                self._pending = self._shared if self._shared is not None else self._last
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
                self._render(pending)
            except Exception as exc:  # keep drawing later frames; report the first failure
                if self._render_error is None:
                    self._render_error = exc

    def _w_tip(self, sample: SceneInput) -> float:
        return float(self._geo.phi_tip @ self._geo.fit_modal(sample.q))

    def _pose(self, sample: SceneInput, exaggeration: float, strain_scale: float) -> BeamPose:
        return self._geo.pose(
            sample.theta,
            sample.q,
            sample.strains,
            exaggeration=exaggeration,
            strain_scale=strain_scale,
        )

    def _render(self, sample: SceneInput) -> None:
        with self._scene_lock:
            geo, k = self._geo, self._exaggeration
            pose = self._pose(sample, k, ViewerPrefs().strain_scale)
            self._trail.add(sample.t, sample.theta, pose.w_tip, geo.arm)
            # A still beam sends nothing: every update makes each client render (~250 ms of
            # frames in viser's client), which costs laptops without a GPU dearly.
            key = (
                sample.theta,
                sample.reference,
                pose.vertices,
                pose.gauge_colors,
                len(self._trail),
            )
            send = self._force_send or self._visibly_changed(key)
            if send:
                self._force_send = False
                self._sent_key = key
                self._frames_sent += 1
                trail_points, trail_colors = self._trail.segments(geo.arm, k)
                nodes = self._nodes
                with self._server.atomic():
                    nodes.hub.wxyz = quat_z(sample.theta)
                    nodes.ghost.wxyz = quat_z(sample.reference)
                    nodes.beam.vertices = pose.vertices.astype(np.float32)
                    nodes.gauges.points = pose.gauge_points
                    nodes.gauges.colors = pose.gauge_colors
                    nodes.trail.points = trail_points
                    nodes.trail.colors = trail_colors
                self._server.flush()
            with self._lock:
                views = [
                    v
                    for v in self._views.values()
                    if v.dirty or (send and v.beam and not isinstance(v.own, SceneInput))
                ]
            for view in views:
                self._draw_view(view, sample)
            self._publish(sample, pose, k)

    def _publish(self, sample: SceneInput, pose: BeamPose, k: float) -> None:
        now = time.monotonic()
        with self._frame_cond:
            self._frame += 1
            self._frame_times.append(now)
            recent = sum(1 for x in self._frame_times if x > now - 1.0)
            self._last = sample
            self._snapshot = SceneSnapshot(
                frame=self._frame,
                t=sample.t,
                hub_angle=sample.theta,
                reference=sample.reference,
                exaggeration=k,
                tip=pose.tip,
                beam_vertices=pose.vertices,
                gauge_points=pose.gauge_points.astype(float),
                gauge_colors=pose.gauge_colors,
                trail_points=len(self._trail),
                fps=float(recent),
                frames_sent=self._frames_sent,
                updates=self._updates,
                clients=len(self._server.get_clients()),
                own_views=sum(1 for v in self._views.values() if v.beam is not None),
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


def _as_input(sample: Mapping[str, float] | SceneInput) -> SceneInput:
    return sample if isinstance(sample, SceneInput) else SceneInput.from_mapping(sample)
