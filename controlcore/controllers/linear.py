"""Discrete linear forms of the controllers, for the margin analysis (``controlcore.margins``).

A controller linearised about a set-point (no saturation, no switching branches) is a discrete
state space from its measurement inputs and the reference to the torque it commands:

    z[k+1] = A z[k] + B u[k],     τ[k] = C z[k] + D u[k],     u = (θ, ε₁..ε_m, θ_d)

θ the encoder angle [rad], εⱼ the gauge strains [-], θ_d the reference value [rad] (its rate
and acceleration are zero for a step). ``Controller.linear_form()`` returns one; the analysis
closes it around the sampled plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["LinearForm", "static_form", "series", "close_last_input", "input_names"]

FloatArray = npt.NDArray[np.float64]


def input_names(n_gauges: int) -> tuple[str, ...]:
    """Names of the inputs u of every controller's linear form."""
    return ("hub_angle", *(f"strain_{j}" for j in range(n_gauges)), "reference")


@dataclass(frozen=True)
class LinearForm:
    """z⁺ = A z + B u, y = C z + D u (one sample period); ``inputs``/``outputs`` name u, y."""

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray
    inputs: tuple[str, ...]
    outputs: tuple[str, ...] = ("torque",)

    def __post_init__(self) -> None:
        n, m, p = self.A.shape[0], self.B.shape[1], self.C.shape[0]
        if self.A.shape != (n, n) or self.B.shape != (n, m) or self.C.shape != (p, n):
            raise ValueError("inconsistent state-space shapes")
        if self.D.shape != (p, m) or len(self.inputs) != m or len(self.outputs) != p:
            raise ValueError("inconsistent input/output sizes")

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    def simulate(self, u: npt.ArrayLike, z0: npt.ArrayLike | None = None) -> FloatArray:
        """Outputs y[k] (N, p) for inputs u[k] (N, m): for tests against the real-time code."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        z = np.zeros(self.n_states) if z0 is None else np.asarray(z0, dtype=float).copy()
        out = np.empty((u.shape[0], self.C.shape[0]))
        for k, uk in enumerate(u):
            out[k] = self.C @ z + self.D @ uk
            z = self.A @ z + self.B @ uk
        return out


def static_form(D: npt.ArrayLike, inputs: tuple[str, ...], outputs: tuple[str, ...]) -> LinearForm:
    """A memoryless map y = D u."""
    D = np.atleast_2d(np.asarray(D, dtype=float))
    return LinearForm(
        np.zeros((0, 0)), np.zeros((0, D.shape[1])), np.zeros((D.shape[0], 0)), D, inputs, outputs
    )


def series(first: LinearForm, second: LinearForm, passthrough: int = 0) -> LinearForm:
    """``second`` fed by (outputs of ``first``, then the last ``passthrough`` inputs of first).

    The passthrough carries inputs that both stages need (the reference) around the first.
    """
    m1, p1 = first.B.shape[1], first.C.shape[0]
    if second.B.shape[1] != p1 + passthrough:
        raise ValueError("second stage takes the first's outputs plus the passthrough inputs")
    # The second stage's input: v = Cv z1 + Dv u, with the passthrough appended.
    Cv = np.vstack([first.C, np.zeros((passthrough, first.n_states))])
    Dv = np.vstack([first.D, np.eye(m1)[m1 - passthrough :]])
    n1, n2 = first.n_states, second.n_states
    A = np.zeros((n1 + n2, n1 + n2))
    A[:n1, :n1] = first.A
    A[n1:, :n1] = second.B @ Cv
    A[n1:, n1:] = second.A
    B = np.vstack([first.B, second.B @ Dv])
    C = np.hstack([second.D @ Cv, second.C])
    D = second.D @ Dv
    return LinearForm(A, B, C, D, first.inputs, second.outputs)


def close_last_input(form: LinearForm) -> LinearForm:
    """Feed the (single) output back into the last input: the torque a law gives its own
    observer. The last input must not reach the output directly (no algebraic loop)."""
    if form.C.shape[0] != 1:
        raise ValueError("close_last_input needs a single output")
    if abs(form.D[0, -1]) > 1e-12:
        raise ValueError("the fed-back input reaches the output directly (algebraic loop)")
    b = form.B[:, -1]
    A = form.A + np.outer(b, form.C[0])
    B = form.B[:, :-1] + np.outer(b, form.D[0, :-1])
    return LinearForm(A, B, form.C, form.D[:, :-1], form.inputs[:-1], form.outputs)
