"""Modal estimation from strain gauges, and rate estimates (PHYSICS.md §7).

Surface strain at gauge j is εⱼ = (h/2)·Σᵢ φᵢ''(rⱼ) qᵢ, i.e. ε = (h/2)·G q with the decoupling
matrix Gⱼᵢ = φᵢ''(rⱼ). With as many gauges as estimated modes, q̂ = (2/h)·G⁻¹ ε. Placing the
gauges at the zeros of the first rejected mode's curvature makes that mode invisible to them,
which is the paper's way to limit spill-over.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from .model import FlexLinkModel
from .modes import clamped_free_modes
from .params import FlexLinkParams
from .signals import UNUSABLE_STATUS, Measurement, Reading

__all__ = [
    "GaugeDecoupler",
    "SingularPlacementError",
    "optimal_gauge_positions",
    "FilteredDerivative",
    "Estimator",
]

FloatArray = npt.NDArray[np.float64]

#: Above this condition number a placement is refused as singular.
MAX_CONDITION = 1e8


class SingularPlacementError(ValueError):
    """The gauge placement cannot separate the modes (decoupling matrix singular)."""


def optimal_gauge_positions(params: FlexLinkParams, n_modes: int = 3) -> FloatArray:
    """Zeros of φ''_{n+1}(r) on the beam: n gauges blind to the first rejected mode [m]."""
    modes = clamped_free_modes(params.beam_length, n_modes + 1)
    zeros = modes.curvature_zeros(n_modes + 1)
    if len(zeros) < n_modes:
        raise SingularPlacementError(f"mode {n_modes + 1} has only {len(zeros)} curvature zeros")
    return zeros[:n_modes]


class GaugeDecoupler:
    """Maps gauge strains to modal coordinates: q̂ = (2/h)·G⁻¹ ε.

    Parameters
    ----------
    params:
        The rig (beam length and thickness).
    positions:
        Gauge positions [m]; by default ``params.gauge_positions``.
    n_modes:
        Modes estimated; equals the number of gauges (square G) unless fewer modes are asked
        for, in which case the least-squares pseudo-inverse is used.
    """

    def __init__(
        self,
        params: FlexLinkParams,
        positions: npt.ArrayLike | None = None,
        n_modes: int | None = None,
    ) -> None:
        pos = np.asarray(params.gauge_positions if positions is None else positions, dtype=float)
        if pos.ndim != 1 or pos.size == 0:
            raise ValueError("positions must be a non-empty 1-D array")
        if not np.all(np.isfinite(pos)) or np.any(pos < 0) or np.any(pos >= params.beam_length):
            raise ValueError(f"gauge positions must lie on the beam [0, {params.beam_length}) m")
        n = pos.size if n_modes is None else int(n_modes)
        if not 1 <= n <= pos.size:
            raise ValueError(f"n_modes must be in [1, {pos.size}] for {pos.size} gauges, got {n}")
        self.positions = pos
        self.n_modes = n
        self.half_thickness = 0.5 * params.beam_thickness
        modes = clamped_free_modes(params.beam_length, n)
        self.G = modes.shape(pos, 2).T  # (n_gauges, n_modes), φᵢ''(rⱼ)
        s = np.linalg.svd(self.G, compute_uv=False)
        self.condition_number = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
        if not math.isfinite(self.condition_number) or self.condition_number > MAX_CONDITION:
            raise SingularPlacementError(
                f"gauge placement {pos.tolist()} m is singular for {n} modes "
                f"(condition number {self.condition_number:.3g})"
            )
        #: q̂ = estimator_matrix @ ε
        self.estimator_matrix = np.linalg.pinv(self.G) / self.half_thickness

    def modal(self, strains: npt.ArrayLike) -> FloatArray:
        """q̂ [m] from strains [-]."""
        return self.estimator_matrix @ np.asarray(strains, dtype=float)

    def strains(self, q: npt.ArrayLike) -> FloatArray:
        """Noise-free strains [-] produced by modal coordinates q (of the estimated modes)."""
        return self.half_thickness * (self.G @ np.asarray(q, dtype=float))


class FilteredDerivative:
    """Tustin discretisation of s/(s/ω_c + 1), vectorised: a differentiator rolled off at ω_c.

    ``reset(x0)`` primes it so that the first output is 0 (no kick from the initial value).
    ``update(x, h)`` takes the measured interval h [s] since the previous sample: the
    coefficients a(h) = (2τ−h)/(2τ+h), b(h) = 2/(2τ+h), τ = 1/ω_c, are those of the nominal dt
    unless h differs from it (a late or stalled reading), so a stall is not read as motion.
    """

    def __init__(self, dt: float, cutoff_rad_s: float, size: int) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be > 0, got {dt}")
        if not (cutoff_rad_s > 0 and math.isfinite(cutoff_rad_s)):
            raise ValueError(f"cutoff_rad_s must be > 0, got {cutoff_rad_s}")
        tau = 1.0 / cutoff_rad_s
        self.dt = float(dt)
        self.tau = tau
        self.b = 2.0 / (2.0 * tau + dt)
        self.a = (2.0 * tau - dt) / (2.0 * tau + dt)
        self.prev = np.zeros(size)
        self.out = np.zeros(size)

    def coefficients(self, h: float) -> tuple[float, float]:
        """(a, b) of the Tustin step over an interval h [s]."""
        if abs(h - self.dt) <= 1e-9 * self.dt + 1e-12:
            return self.a, self.b
        return (2.0 * self.tau - h) / (2.0 * self.tau + h), 2.0 / (2.0 * self.tau + h)

    def reset(self, x0: npt.ArrayLike | None = None) -> None:
        self.prev[:] = 0.0 if x0 is None else x0
        self.out[:] = 0.0

    def update(self, x: FloatArray, h: float | None = None) -> FloatArray:
        """Real-time path: the derivative estimate (a view, overwritten next call).

        ``h`` [s] is the interval since the previous sample (None: the nominal dt); h <= 0 (a
        repeated reading) leaves the estimate unchanged.
        """
        if h is not None and h <= 0.0:
            return self.out
        a, b = (self.a, self.b) if h is None else self.coefficients(h)
        self.out *= a
        self.out += b * (x - self.prev)
        self.prev[:] = x
        return self.out


class Estimator:
    """Reading → Measurement: θ, θ̇, q̂, q̂̇, tip deflection/angle and root moment.

    Uses only what the rig senses (encoder angle, gauge strains). The root moment and tip
    deflection come from the modal estimate. The Measurement is updated in place and returned.
    Rates use the measured interval between readings (``Reading.t``), not the nominal dt.
    """

    def __init__(
        self,
        model: FlexLinkModel,
        dt: float = 1e-3,
        *,
        rate_cutoff_rad_s: float = 300.0,
        modal_rate_cutoff_rad_s: float = 600.0,
        decoupler: GaugeDecoupler | None = None,
    ) -> None:
        p = model.params
        self.model = model
        self.dt = dt
        self.decoupler = decoupler or GaugeDecoupler(p)
        n = self.decoupler.n_modes
        modes = clamped_free_modes(p.beam_length, n)
        self.n_modal = n
        self.tip_row = modes.shape([p.beam_length])[:, 0]
        self._arm = p.hub_radius + p.beam_length
        #: rows over q̂ giving ŵ(L) [m] and M̂₀ [N m]
        self.moment_row = p.flexural_rigidity * (
            modes.root_curvature - p.hub_radius * modes.root_shear
        )
        self._E = self.decoupler.estimator_matrix
        self.hub_rate_filter = FilteredDerivative(dt, rate_cutoff_rad_s, 1)
        self.modal_rate_filter = FilteredDerivative(dt, modal_rate_cutoff_rad_s, n)
        self._theta_prev = 0.0
        self._rate = 0.0
        self._t_prev = 0.0
        self.measurement = Measurement(
            strains=np.zeros(self.decoupler.positions.size),
            modal=np.zeros(n),
            modal_rate=np.zeros(n),
        )
        self._primed = False

    def reset(self) -> None:
        self._primed = False
        self.hub_rate_filter.reset()
        self.modal_rate_filter.reset()

    def update(self, reading: Reading) -> Measurement:
        """Real-time path: no I/O, small fixed-size arrays only."""
        m = self.measurement
        strains = reading.strains
        theta = reading.hub_angle
        # One reduction instead of isfinite+all: NaN and ±inf survive a sum.
        finite = math.isfinite(theta) and math.isfinite(strains.sum())
        m.t = reading.t
        m.status = reading.status
        m.valid = finite and not (reading.status & UNUSABLE_STATUS)
        if not finite:
            # Keep the last good estimate; the supervisor faults on valid=False this cycle.
            return m
        q = self._E @ strains
        hub = self.hub_rate_filter
        if not self._primed:
            self._theta_prev = theta
            self._rate = 0.0
            self._t_prev = reading.t - self.dt
            self.modal_rate_filter.reset(q)
            self._primed = True
        h = reading.t - self._t_prev
        if h > 0.0:
            # Scalar Tustin differentiator in plain floats (cheaper than a 1-element array),
            # over the measured interval: a late reading is not read as a fast move.
            a, b = hub.coefficients(h)
            self._rate = a * self._rate + b * (theta - self._theta_prev)
            self._theta_prev = theta
            self._t_prev = reading.t
            m.modal_rate[:] = self.modal_rate_filter.update(q, h)
        m.hub_angle = theta
        m.hub_rate = self._rate
        m.strains[:] = strains
        m.modal[:] = q
        tip = float(self.tip_row @ q)
        m.tip_deflection = tip
        m.tip_angle = theta + tip / self._arm
        m.root_moment = float(self.moment_row @ q)
        return m

    #: outputs of ``linear_form`` (the Measurement fields a law reads, in order)
    def linear_outputs(self) -> tuple[str, ...]:
        n, ng = self.n_modal, self.decoupler.positions.size
        return (
            "hub_angle",
            "hub_rate",
            *(f"modal_{i}" for i in range(n)),
            *(f"modal_rate_{i}" for i in range(n)),
            "tip_deflection",
            "root_moment",
            *(f"strain_{j}" for j in range(ng)),
        )

    def linear_form(self):
        """This estimator at the nominal dt as a discrete state space (θ, ε…, θ_d) → outputs.

        States: (θ̇[k−1], θ[k−1], q̂̇[k−1], q̂[k−1]) of the two Tustin differentiators; θ_d is
        carried for the law downstream and not used here. Outputs: ``linear_outputs()``.
        """
        from .controllers.linear import LinearForm, input_names

        n, ng = self.n_modal, self.decoupler.positions.size
        E = self._E  # q̂ = E ε
        ah, bh = self.hub_rate_filter.a, self.hub_rate_filter.b
        am, bm = self.modal_rate_filter.a, self.modal_rate_filter.b
        nz, nu = 2 + 2 * n, 2 + ng
        A, B = np.zeros((nz, nz)), np.zeros((nz, nu))
        outs = self.linear_outputs()
        C, D = np.zeros((len(outs), nz)), np.zeros((len(outs), nu))
        # hub rate: r[k] = a r[k-1] − b θ[k-1] + b θ[k]
        A[0, 0], A[0, 1], B[0, 0] = ah, -bh, bh
        B[1, 0] = 1.0
        C[1, 0], C[1, 1], D[1, 0] = ah, -bh, bh
        D[0, 0] = 1.0
        iv, iq = slice(2, 2 + n), slice(2 + n, 2 + 2 * n)
        eye = np.eye(n)
        A[iv, iv], A[iv, iq], B[iv, 1 : 1 + ng] = am * eye, -bm * eye, bm * E
        B[iq, 1 : 1 + ng] = E
        D[2 : 2 + n, 1 : 1 + ng] = E
        C[2 + n : 2 + 2 * n, iv], C[2 + n : 2 + 2 * n, iq] = am * eye, -bm * eye
        D[2 + n : 2 + 2 * n, 1 : 1 + ng] = bm * E
        D[2 + 2 * n, 1 : 1 + ng] = self.tip_row @ E
        D[3 + 2 * n, 1 : 1 + ng] = self.moment_row @ E
        D[4 + 2 * n :, 1 : 1 + ng] = np.eye(ng)
        return LinearForm(A, B, C, D, input_names(ng), outs)
