"""The coupled hub–beam assumed-modes model (PHYSICS.md §3).

Generalised coordinates x = (θ, q₁..qₙ): hub angle [rad] and clamped-free modal coordinates
[m, since φᵢ(L) = ±1 the tip deflection is Σ±qᵢ]. From
    T = ½ I_h θ̇² + ½∫₀ᴸ ρA[(R+r)θ̇ + ẇ]² dr + payload,   V = ½∫₀ᴸ EI w''² dr
    M ẍ + D ẋ + K x = [τ, 0, …, 0]ᵀ.
A tip payload (mass m_p, inertia J_p) enters as its lumped kinetic energy
½m_p[(R+L)θ̇ + ẇ(L)]² + ½J_p[θ̇ + ẇ'(L)]², which is the assumed-modes form of the end-mass
boundary condition.

State for the first-order form: s = (θ, q, θ̇, q̇), size 2(n+1); input τ [N m].

The paper's reduced model (17)–(18), which drops the coupling, is available as
``FlexLinkModel(..., variant="paper_reduced")`` for comparison only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg

from .modes import MAX_MODES, clamped_free_modes
from .params import FlexLinkParams

__all__ = ["FlexLinkModel", "ModelVariant", "OUTPUT_NAMES"]

FloatArray = npt.NDArray[np.float64]
ModelVariant = Literal["coupled", "paper_reduced"]

#: Named scalar outputs available from ``FlexLinkModel.output_matrix``.
OUTPUT_NAMES = ("hub_angle", "hub_rate", "tip_deflection", "tip_angle", "root_moment")
_MATRIX_OUTPUTS = ("strain", "y_mir", "modal", "modal_rate")


@dataclass(frozen=True)
class _Matrices:
    M: FloatArray
    D: FloatArray
    K: FloatArray


class FlexLinkModel:
    """Linear model of the flexible link on its hub.

    Parameters
    ----------
    params:
        Physical parameters in SI.
    n_modes:
        Number of clamped-free modes kept, 1..20.
    variant:
        ``"coupled"`` (default, physically right) or ``"paper_reduced"`` — the paper's (17)–(18):
        rigid inertia I_h + ρAL³/2 and modes driven by Nᵢτ with no hub coupling.
    """

    def __init__(
        self,
        params: FlexLinkParams | None = None,
        n_modes: int = 3,
        *,
        variant: ModelVariant = "coupled",
    ) -> None:
        if isinstance(n_modes, bool) or not isinstance(n_modes, int):
            raise ValueError(f"n_modes must be an integer, got {n_modes!r}")
        if not 1 <= n_modes <= MAX_MODES:
            raise ValueError(f"n_modes must be in [1, {MAX_MODES}], got {n_modes}")
        if variant not in ("coupled", "paper_reduced"):
            raise ValueError(f"variant must be 'coupled' or 'paper_reduced', got {variant!r}")
        self.params = params if params is not None else FlexLinkParams.paper()
        self.n_modes = n_modes
        self.variant: ModelVariant = variant
        p = self.params
        self.modes = clamped_free_modes(p.beam_length, n_modes)
        self.clamped_free_omegas: FloatArray = self.modes.frequencies(
            p.flexural_rigidity, p.linear_density
        )
        self._mat = self._build_matrices()
        self.A, self.B = self._build_state_space()
        self.system_omegas: FloatArray = self._system_omegas()

    # --- construction --------------------------------------------------------------------
    @property
    def coupling(self) -> FloatArray:
        """Mᵢ = −(Rβᵢ + γᵢ)/αᵢ: qᵢ'' + ωᵢ² qᵢ = Mᵢ θ̈ (the paper's (6)–(7), physical sign)."""
        p, m = self.params, self.modes
        return -(p.hub_radius * m.mu + m.gamma) / m.alpha

    @property
    def paper_n(self) -> FloatArray:
        """The paper's Nᵢ = 2Mᵢ/(ρAL³) [1/(kg m)], used by its reduced model (18)."""
        p = self.params
        return 2.0 * self.coupling / (p.linear_density * p.beam_length**3)

    def _build_matrices(self) -> _Matrices:
        p, m, n = self.params, self.modes, self.n_modes
        rho_a = p.linear_density
        arm = p.hub_radius + p.beam_length
        omega = self.clamped_free_omegas
        zeta = np.array([p.damping_ratio(i) for i in range(n)])
        modal_mass = rho_a * m.alpha
        K = np.zeros((n + 1, n + 1))
        D = np.zeros((n + 1, n + 1))
        M = np.zeros((n + 1, n + 1))
        K[1:, 1:] = np.diag(modal_mass * omega**2)
        D[0, 0] = p.hub_friction
        D[1:, 1:] = np.diag(2.0 * zeta * omega * modal_mass)
        if self.variant == "coupled":
            tip_phi = m.shape([p.beam_length])[:, 0]
            tip_slope = m.tip_slope
            M[0, 0] = p.total_inertia
            cross = rho_a * (p.hub_radius * m.mu + m.gamma)
            cross = cross + p.payload_mass * arm * tip_phi + p.payload_inertia * tip_slope
            M[0, 1:] = cross
            M[1:, 0] = cross
            M[1:, 1:] = (
                np.diag(modal_mass)
                + p.payload_mass * np.outer(tip_phi, tip_phi)
                + p.payload_inertia * np.outer(tip_slope, tip_slope)
            )
        else:
            # (17)–(18): decoupled. Scale each modal row so that q̈ + ω²q = Nᵢτ holds exactly:
            # with modal "mass" mᵢ the equation mᵢq̈ + kᵢq = τ·(mᵢNᵢ) is written via the input map.
            M[0, 0] = p.hub_inertia + 0.5 * rho_a * p.beam_length**3
            M[1:, 1:] = np.diag(modal_mass)
        return _Matrices(M=M, D=D, K=K)

    @property
    def input_vector(self) -> FloatArray:
        """Generalised force per unit torque: e₁ for the coupled model; (1, mᵢNᵢ) for (18)."""
        n = self.n_modes
        b = np.zeros(n + 1)
        b[0] = 1.0
        if self.variant == "paper_reduced":
            b[1:] = self.params.linear_density * self.modes.alpha * self.paper_n
        return b

    def _build_state_space(self) -> tuple[FloatArray, FloatArray]:
        n1 = self.n_modes + 1
        Minv = np.linalg.inv(self._mat.M)
        A = np.zeros((2 * n1, 2 * n1))
        A[:n1, n1:] = np.eye(n1)
        A[n1:, :n1] = -Minv @ self._mat.K
        A[n1:, n1:] = -Minv @ self._mat.D
        B = np.zeros((2 * n1, 1))
        B[n1:, 0] = Minv @ self.input_vector
        return A, B

    def _system_omegas(self) -> FloatArray:
        """Undamped frequencies of the free hub + beam: nonzero √eig(M⁻¹K) [rad/s]."""
        ev = scipy.linalg.eigh(self._mat.K, self._mat.M, eigvals_only=True)
        ev = np.sort(np.clip(ev, 0.0, None))
        return np.sqrt(ev[1:])

    # --- matrices and outputs ------------------------------------------------------------
    @property
    def M(self) -> FloatArray:
        return self._mat.M.copy()

    @property
    def D(self) -> FloatArray:
        return self._mat.D.copy()

    @property
    def K(self) -> FloatArray:
        return self._mat.K.copy()

    @property
    def n_states(self) -> int:
        return 2 * (self.n_modes + 1)

    @property
    def gauge_positions(self) -> FloatArray:
        return np.array(self.params.gauge_positions)

    def deflection_row(self, r: npt.ArrayLike, derivative: int = 0) -> FloatArray:
        """Rows mapping q to w^{(k)}(r): shape (len(r), n)."""
        return self.modes.shape(r, derivative).T

    def strain_matrix(self, positions: npt.ArrayLike | None = None) -> FloatArray:
        """ε = S q at the gauges, S = (h/2)·φ''(rⱼ), shape (n_gauges, n)."""
        pos = self.gauge_positions if positions is None else positions
        return 0.5 * self.params.beam_thickness * self.deflection_row(pos, 2)

    def root_moment_row(self) -> FloatArray:
        """M₀ = EI·(w''(0) − R·w'''(0)) as a row over q [N m per m of q]."""
        p, m = self.params, self.modes
        return p.flexural_rigidity * (m.root_curvature - p.hub_radius * m.root_shear)

    def mir_row(self, modal_weights: npt.ArrayLike) -> FloatArray:
        """y_MIR = (R+L)θ − Σ kᵢqᵢ over the configuration (θ, q); the paper has R = 0."""
        k = np.broadcast_to(np.asarray(modal_weights, dtype=float), (self.n_modes,))
        row = np.zeros(self.n_modes + 1)
        row[0] = self.params.hub_radius + self.params.beam_length
        row[1:] = -k
        return row

    def output_matrix(self, name: str, *, modal_weights: npt.ArrayLike | None = None) -> FloatArray:
        """C (rows × n_states) of a named output of the state s = (θ, q, θ̇, q̇).

        Names: hub_angle [rad], hub_rate [rad/s], tip_deflection [m], tip_angle [rad],
        strain (one row per gauge, dimensionless), root_moment [N m], y_mir [m] (needs
        ``modal_weights``), modal (q, n rows) and modal_rate (q̇, n rows).
        """
        n, n1 = self.n_modes, self.n_modes + 1
        C = np.zeros((1, self.n_states))
        arm = self.params.hub_radius + self.params.beam_length
        tip = self.deflection_row([self.params.beam_length])[0]
        if name == "hub_angle":
            C[0, 0] = 1.0
        elif name == "hub_rate":
            C[0, n1] = 1.0
        elif name == "tip_deflection":
            C[0, 1:n1] = tip
        elif name == "tip_angle":
            C[0, 0] = 1.0
            C[0, 1:n1] = tip / arm
        elif name == "root_moment":
            C[0, 1:n1] = self.root_moment_row()
        elif name == "strain":
            S = self.strain_matrix()
            C = np.zeros((S.shape[0], self.n_states))
            C[:, 1:n1] = S
        elif name == "y_mir":
            if modal_weights is None:
                raise ValueError("y_mir needs modal_weights")
            C[0, :n1] = self.mir_row(modal_weights)
        elif name == "modal":
            C = np.zeros((n, self.n_states))
            C[:, 1:n1] = np.eye(n)
        elif name == "modal_rate":
            C = np.zeros((n, self.n_states))
            C[:, n1 + 1 :] = np.eye(n)
        else:
            raise ValueError(
                f"unknown output {name!r}; choose from {OUTPUT_NAMES + _MATRIX_OUTPUTS}"
            )
        return C

    def deflection(self, r: npt.ArrayLike, q: npt.ArrayLike) -> FloatArray:
        """w(r) = Σ φᵢ(r) qᵢ [m] along the beam for modal coordinates q."""
        return self.deflection_row(r) @ np.asarray(q, dtype=float)

    # --- energy and transfer functions ---------------------------------------------------
    def energy(self, state: npt.ArrayLike) -> float:
        """½ẋᵀMẋ + ½xᵀKx [J] of a state s = (x, ẋ) (coupled model)."""
        s = np.asarray(state, dtype=float)
        n1 = self.n_modes + 1
        x, v = s[..., :n1], s[..., n1:]
        return 0.5 * np.einsum("...i,ij,...j->...", v, self._mat.M, v) + 0.5 * np.einsum(
            "...i,ij,...j->...", x, self._mat.K, x
        )

    def angular_momentum(self, state: npt.ArrayLike) -> float:
        """First row of M ẋ [kg m²/s]: conserved with b_R = 0 and no torque."""
        s = np.asarray(state, dtype=float)
        n1 = self.n_modes + 1
        return s[..., n1:] @ self._mat.M[0]

    def transfer_zeros(self, output: str = "hub_angle") -> FloatArray:
        """Undamped zeros [rad/s] of τ → output; for hub_angle they are the clamped-free ω."""
        if output != "hub_angle":
            raise ValueError("only the hub_angle zeros are available in closed form")
        # Zeros of τ→θ: the modal block of (K − ω²M) with θ held, i.e. eig(K_qq, M_qq).
        ev = scipy.linalg.eigh(self._mat.K[1:, 1:], self._mat.M[1:, 1:], eigvals_only=True)
        return np.sqrt(np.sort(ev))

    def describe(self) -> dict:
        """A JSON-ready summary for the UI and the API."""
        return {
            "variant": self.variant,
            "n_modes": self.n_modes,
            "clamped_free_omegas_rad_s": self.clamped_free_omegas.tolist(),
            "system_omegas_rad_s": self.system_omegas.tolist(),
            "total_inertia_kg_m2": float(self._mat.M[0, 0]),
            "coupling": self.coupling.tolist(),
        }
