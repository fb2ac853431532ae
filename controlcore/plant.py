"""Discrete-time plant: the model stepped at a fixed dt with an exact zero-order hold.

s[k+1] = Φ s[k] + Γ τ[k],  Φ = e^{A dt},  Γ = ∫₀^dt e^{Aσ} dσ B, both from one matrix
exponential of the augmented matrix [[A, B], [0, 0]]·dt. Deterministic: no randomness here
(sensor noise lives in ``sensors``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import scipy.linalg

from .model import FlexLinkModel

__all__ = ["Plant", "BatchPlant", "discretize", "split_gammas", "replay_states"]

FloatArray = npt.NDArray[np.float64]


def discretize(A: FloatArray, B: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact ZOH discretisation (Φ, Γ) of ṡ = A s + B u over dt [s]."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    E = scipy.linalg.expm(aug * dt)
    return E[:n, :n].copy(), E[:n, n:].copy()


def split_gammas(
    A: FloatArray, B: FloatArray, dt: float, first: float
) -> tuple[FloatArray, FloatArray]:
    """(Γ_a, Γ_b) of a period whose input is u_a for ``first`` [s], then u_b for the rest.

    s[k+1] = Φ s[k] + Γ_a u_a + Γ_b u_b with Γ_a = e^{A(dt−first)} Γ(first) and
    Γ_b = Γ(dt − first): the exact ZOH step split at ``first`` (a transport delay's fraction of
    a period). Γ_a + Γ_b is the whole period's Γ.
    """
    if not (np.isfinite(first) and 0.0 < first < dt):
        raise ValueError(f"first must be in (0, dt={dt}), got {first}")
    _, gamma_first = discretize(A, B, first)
    phi_rest, gamma_rest = discretize(A, B, dt - first)
    return phi_rest @ gamma_first, gamma_rest


def replay_states(
    Phi: FloatArray, Gamma: FloatArray, s0: FloatArray, torques: FloatArray, block: int = 32
) -> FloatArray:
    """States s[0..N-1] of s[k+1] = Φ s[k] + Γ τ[k] for a recorded torque sequence τ (N,).

    The recursion a Plant steps, in three matrix products instead of N small ones: with blocks
    of B steps, s[aB+i] = Φⁱ x_a + Σ_{j<i} Φ^{i-1-j} Γ τ[aB+j], where the block start states
    x_a come from a short recursion x_{a+1} = Φᴮ x_a + Σ_j Φ^{B-1-j} Γ τ[aB+j]. Lets the offline
    simulator log only the torque in its hot loop.
    """
    u = np.asarray(torques, dtype=float)
    n, N = s0.size, u.size
    if N == 0:
        return np.empty((0, n))
    B = max(1, min(block, N))
    nb = -(-N // B)
    ub = np.zeros(nb * B)
    ub[:N] = u
    ub = ub.reshape(nb, B)
    gamma = Gamma[:, 0]
    powers = np.empty((B + 1, n, n))  # Φ⁰ … Φᴮ
    powers[0] = np.eye(n)
    for i in range(1, B + 1):
        powers[i] = Phi @ powers[i - 1]
    impulse = powers[:B] @ gamma  # (B, n): Φⁱ Γ
    # Block-to-block: forcing of every block at once, then nb small steps.
    forcing = ub @ impulse[::-1]  # (nb, n): Σ_j Φ^{B-1-j} Γ τ[aB+j]
    starts = np.empty((nb, n))
    x = np.asarray(s0, dtype=float)
    PhiB = powers[B]
    for a in range(nb):
        starts[a] = x
        x = PhiB @ x + forcing[a]
    # Within blocks: toeplitz[j, i, :] = Φ^{i-1-j} Γ for j < i, else 0.
    toeplitz = np.zeros((B, B, n))
    for i in range(1, B):
        toeplitz[:i, i, :] = impulse[i - 1 :: -1]
    out = starts @ powers[:B].reshape(B * n, n).T  # row a: (Φ⁰ x_a, Φ¹ x_a, …)
    out += ub @ toeplitz.reshape(B, B * n)
    return out.reshape(nb * B, n)[:N]


def _initial_state(
    model: FlexLinkModel,
    hub_angle: float = 0.0,
    modal: npt.ArrayLike | None = None,
    hub_rate: float = 0.0,
    modal_rate: npt.ArrayLike | None = None,
) -> FloatArray:
    n = model.n_modes
    s = np.zeros(model.n_states)
    s[0] = hub_angle
    s[n + 1] = hub_rate
    if modal is not None:
        q = np.asarray(modal, dtype=float)
        if q.shape != (n,):
            raise ValueError(f"modal must have shape ({n},), got {q.shape}")
        s[1 : n + 1] = q
    if modal_rate is not None:
        qd = np.asarray(modal_rate, dtype=float)
        if qd.shape != (n,):
            raise ValueError(f"modal_rate must have shape ({n},), got {qd.shape}")
        s[n + 2 :] = qd
    if not np.all(np.isfinite(s)):
        raise ValueError("initial conditions must be finite")
    return s


class Plant:
    """One plant, holding its state s = (θ, q, θ̇, q̇) and its time t [s]."""

    def __init__(self, model: FlexLinkModel, dt: float = 1e-3) -> None:
        self.model = model
        self.dt = float(dt)
        self.Phi, self.Gamma = discretize(model.A, model.B, self.dt)
        self._gamma = self.Gamma[:, 0].copy()
        self.state = np.zeros(model.n_states)
        self.t = 0.0
        self._initial = self.state.copy()

    def reset(
        self,
        hub_angle: float = 0.0,
        modal: npt.ArrayLike | None = None,
        *,
        hub_rate: float = 0.0,
        modal_rate: npt.ArrayLike | None = None,
    ) -> FloatArray:
        """Set the initial conditions (angle [rad], modal displacement [m]) and t = 0."""
        self._initial = _initial_state(self.model, hub_angle, modal, hub_rate, modal_rate)
        self.state = self._initial.copy()
        self.t = 0.0
        return self.state

    def step(self, torque: float) -> FloatArray:
        """Advance one period with the torque [N m] held; returns the new state."""
        self.state = self.Phi @ self.state + self._gamma * torque
        self.t += self.dt
        return self.state

    @property
    def hub_angle(self) -> float:
        return float(self.state[0])

    @property
    def modal(self) -> FloatArray:
        return self.state[1 : self.model.n_modes + 1]


class BatchPlant:
    """Many plants advanced together: one set of models (or one model) × initial conditions.

    ``states`` has shape (N, n_states). Plants sharing one model use one matrix product per step;
    different parameter sets (all with the same n_modes) use a batched product.
    """

    def __init__(
        self,
        models: FlexLinkModel | list[FlexLinkModel],
        dt: float = 1e-3,
        n: int | None = None,
    ) -> None:
        self.dt = float(dt)
        if isinstance(models, FlexLinkModel):
            if n is None or n < 1:
                raise ValueError("n (number of plants) is required with a single model")
            Phi, Gamma = discretize(models.A, models.B, self.dt)
            self._shared = True
            self.PhiT = Phi.T.copy()
            self.gamma = Gamma[:, 0].copy()
            self.n = n
            self.n_states = models.n_states
        else:
            if not models:
                raise ValueError("models must not be empty")
            sizes = {m.n_states for m in models}
            if len(sizes) != 1:
                raise ValueError("all models in a batch must have the same n_modes")
            pairs = [discretize(m.A, m.B, self.dt) for m in models]
            self._shared = False
            self.Phi = np.stack([p[0] for p in pairs])
            self.gamma = np.stack([p[1][:, 0] for p in pairs])
            self.n = len(models)
            self.n_states = sizes.pop()
        self.states = np.zeros((self.n, self.n_states))
        self._next = np.empty_like(self.states)

    def reset(self, states: npt.ArrayLike | None = None) -> FloatArray:
        """Set all states at once, shape (N, n_states); zeros by default."""
        if states is None:
            self.states = np.zeros((self.n, self.n_states))
        else:
            s = np.array(states, dtype=float)
            if s.shape != (self.n, self.n_states):
                raise ValueError(f"states must have shape {(self.n, self.n_states)}, got {s.shape}")
            self.states = s
        self._next = np.empty_like(self.states)
        return self.states

    def step(self, torques: npt.ArrayLike) -> FloatArray:
        """Advance every plant one period; torques shape (N,) [N m]."""
        u = np.asarray(torques, dtype=float)
        if self._shared:
            np.matmul(self.states, self.PhiT, out=self._next)
            self._next += u[:, None] * self.gamma[None, :]
        else:
            np.einsum("nij,nj->ni", self.Phi, self.states, out=self._next)
            self._next += u[:, None] * self.gamma
        self.states, self._next = self._next, self.states
        return self.states
