"""Beam geometry for the 3D view: pure numpy, no viser.

The beam is drawn as a deforming strip of its real section (b × h, length L) from
w(r, t) = Σ φᵢ(r) qᵢ, rotated by the hub angle θ (horizontal plane, +θ counter-clockwise seen
from above, +w towards increasing θ). ``BeamGeometry`` holds what a model fixes (stations, mode
shapes at the stations, the gauges and the tip); ``BeamGeometry.pose`` turns one sample into
world vertices, gauge markers and the tip. ``TipTrail`` keeps the last seconds of tip history.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from controlcore.model import FlexLinkModel

__all__ = [
    "BEAM_HEIGHT",
    "N_STATIONS",
    "TRAIL_SECONDS",
    "DEFAULT_STRAIN_SCALE",
    "BeamGeometry",
    "BeamPose",
    "TipTrail",
    "beam_vertices",
    "beam_faces",
    "strain_colors",
    "quat_z",
]

FloatArray = npt.NDArray[np.float64]

#: Stations along the beam; 32 segments still draw the third mode (two nodes) smoothly, and
#: every frame sends 4 vertices per station to every viewer (12 B each: 1.6 kB at 33).
N_STATIONS = 33
#: Height of the beam's mid-plane above the ground grid [m].
BEAM_HEIGHT = 0.12
#: Seconds of tip history drawn as the trail.
TRAIL_SECONDS = 1.5
#: The trail takes a new point once the tip moved this far [m].
TRAIL_MIN_STEP_M = 2e-5
#: Default full scale of the gauge colours [-] (300 µε).
DEFAULT_STRAIN_SCALE = 300e-6

_TRAIL_COLOR = np.array([200, 0, 150], dtype=float)
_BACKGROUND = np.array([255, 255, 255], dtype=float)
#: Gauge markers sit this far outside the beam's +y face [m], so they are never hidden in it.
_GAUGE_STANDOFF_M = 0.004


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


def quat_z(angle: float) -> FloatArray:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle`` [rad] about +z."""
    return np.array([math.cos(0.5 * angle), 0.0, 0.0, math.sin(0.5 * angle)])


@dataclass(frozen=True)
class BeamPose:
    """One drawn pose of the beam (world coordinates, metres)."""

    vertices: FloatArray  # (4·N_STATIONS, 3)
    tip: tuple[float, float, float]  # tip centre as drawn
    w_tip: float  # [m] true (not exaggerated) tip deflection
    gauge_points: npt.NDArray[np.float32]  # (n_gauges, 3)
    gauge_colors: npt.NDArray[np.uint8]  # (n_gauges, 3)


class BeamGeometry:
    """What a model fixes about the drawing: section, stations, mode shapes, gauges."""

    def __init__(self, model: FlexLinkModel, n_stations: int = N_STATIONS) -> None:
        p = model.params
        self.model = model
        self.length = p.beam_length
        self.width = p.beam_width
        self.thickness = p.beam_thickness
        self.hub_radius = p.hub_radius
        self.arm = p.hub_radius + p.beam_length  # [m] axis to tip
        self.stations = np.linspace(0.0, p.beam_length, n_stations)
        self.phi = model.deflection_row(self.stations)  # (N, n_modes)
        self.gauge_r = np.asarray(p.gauge_positions, dtype=float)
        self.phi_gauges = model.deflection_row(self.gauge_r)
        self.phi_tip = model.deflection_row([p.beam_length])[0]
        self.faces = beam_faces(n_stations)

    @property
    def n_modes(self) -> int:
        return int(self.phi.shape[1])

    @property
    def n_gauges(self) -> int:
        return int(self.gauge_r.size)

    def fit_modal(self, q: FloatArray) -> FloatArray:
        """``q`` cut or zero-padded to this model's modes (a row may carry more or fewer)."""
        out = np.zeros(self.n_modes)
        n = min(self.n_modes, q.size)
        out[:n] = q[:n]
        return out

    def fit_strains(self, strains: FloatArray) -> FloatArray:
        out = np.zeros(self.n_gauges)
        n = min(self.n_gauges, strains.size)
        out[:n] = strains[:n]
        return out

    def straight(self, *, width_scale: float = 1.0, thickness_scale: float = 1.0) -> FloatArray:
        """Vertices of the undeflected beam at θ = 0 (the ghost uses a thicker one)."""
        return beam_vertices(
            self.stations,
            np.zeros_like(self.stations),
            0.0,
            width=self.width * width_scale,
            thickness=self.thickness * thickness_scale,
            hub_radius=self.hub_radius,
        )

    def pose(
        self,
        theta: float,
        q: FloatArray,
        strains: FloatArray,
        *,
        exaggeration: float = 1.0,
        strain_scale: float = DEFAULT_STRAIN_SCALE,
    ) -> BeamPose:
        """The beam at hub angle ``theta`` [rad] with modal coordinates ``q`` [m]; only the
        deflection is multiplied by ``exaggeration`` (the arm's reach is not)."""
        q = self.fit_modal(q)
        k = exaggeration
        vertices = beam_vertices(
            self.stations,
            (self.phi @ q) * k,
            theta,
            width=self.width,
            thickness=self.thickness,
            hub_radius=self.hub_radius,
        )
        c, s = math.cos(theta), math.sin(theta)
        w_tip = float(self.phi_tip @ q)
        tip = (c * self.arm - s * w_tip * k, s * self.arm + c * w_tip * k, BEAM_HEIGHT)
        # Gauges sit on the beam's +y face at their stations.
        x_g = self.hub_radius + self.gauge_r
        y_g = (self.phi_gauges @ q) * k + 0.5 * self.thickness + _GAUGE_STANDOFF_M
        gauge_points = np.column_stack(
            [c * x_g - s * y_g, s * x_g + c * y_g, np.full_like(x_g, BEAM_HEIGHT)]
        ).astype(np.float32)
        colors = strain_colors(self.fit_strains(strains), strain_scale)
        return BeamPose(vertices, tip, w_tip, gauge_points, colors)


class TipTrail:
    """The last ``seconds`` of tip history as (t, θ, w_tip), taking a point only when the tip
    moved (a still beam then changes nothing) and restarting when time goes back."""

    def __init__(self, seconds: float = TRAIL_SECONDS, min_step_m: float = TRAIL_MIN_STEP_M):
        self.seconds = seconds
        self.min_step_m = min_step_m
        self._points: deque[tuple[float, float, float]] = deque()

    def __len__(self) -> int:
        return len(self._points)

    def add(self, t: float, theta: float, w_tip: float, arm: float) -> None:
        pts = self._points
        if pts and t < pts[-1][0]:
            pts.clear()
        if not pts or (
            t > pts[-1][0]
            and abs(theta - pts[-1][1]) * arm + abs(w_tip - pts[-1][2]) > self.min_step_m
        ):
            pts.append((t, theta, w_tip))
        while pts and pts[0][0] < t - self.seconds:
            pts.popleft()

    def segments(
        self, arm: float, exaggeration: float
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
        """Line segments (m-1, 2, 3) and their colours, fading from the background colour
        (oldest point) to the trail colour (newest); one invisible segment while too short."""
        if len(self._points) < 2:
            return np.zeros((1, 2, 3), dtype=np.float32), np.full((1, 2, 3), 255, dtype=np.uint8)
        tr = np.array(self._points)  # (m, 3): t, θ, w_tip
        c, s = np.cos(tr[:, 1]), np.sin(tr[:, 1])
        wk = tr[:, 2] * exaggeration
        pts = np.column_stack([c * arm - s * wk, s * arm + c * wk, np.full(len(tr), BEAM_HEIGHT)])
        segments = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
        return segments, self._fade(len(tr))

    @staticmethod
    def _fade(m: int) -> npt.NDArray[np.uint8]:
        # By position, newest last, not by age: the colours then stay the same from frame to
        # frame (viser sends an unchanged array to no one) and change only with the count.
        age = np.linspace(1.0, 0.0, m)
        colors = _TRAIL_COLOR[None, :] + (_BACKGROUND - _TRAIL_COLOR)[None, :] * age[:, None] ** 0.7
        seg_colors = np.stack([colors[:-1], colors[1:]], axis=1)
        return np.round(seg_colors).astype(np.uint8)
