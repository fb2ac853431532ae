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

__all__ = ["Plant", "BatchPlant", "discretize"]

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
