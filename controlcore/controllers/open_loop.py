"""``open_loop``: a torque profile for identification runs (no feedback at all).

Profiles, with local time τ = t − t₀ − start_s (t₀: the time of the first update after a reset
or a switch, so a profile always starts when the controller takes over):

- ``constant``: τ_m = amplitude while 0 ≤ τ < duration_s (``None``: for ever);
- ``pulse``: amplitude for ``pulse_width_s``, then 0 (an impulse-like excitation);
- ``chirp``: amplitude·sin(2π(f0 τ + (f1 − f0) τ²/(2T))), a linear sweep over T = duration_s
  (default 10 s), then 0;
- ``multisine``: Σₖ sin(2π fₖ τ + φₖ) with Schroeder phases φₖ = −πk(k−1)/K (low crest
  factor), scaled so its peak is ``amplitude``; for ever or for ``duration_s``.

The amplitude is in N·m; it is not limited here beyond the gain bounds (the safety supervisor
saturates at the rig's limit). Frequencies must stay below half the loop rate 1/(2·dt).
The reference is ignored.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from ..signals import Measurement, RefSample
from .base import Controller, Gains, register
from .linear import LinearForm, input_names, static_form

__all__ = ["OpenLoop", "OpenLoopGains"]


class OpenLoopGains(Gains):
    """Parameters of the torque profile (SI)."""

    profile: Literal["constant", "pulse", "chirp", "multisine"] = Field(
        "constant", description="constant, pulse, chirp or multisine"
    )
    amplitude: float = Field(0.1, ge=-50.0, le=50.0, description="torque amplitude [N m]")
    start_s: float = Field(0.0, ge=0.0, le=3600.0, description="delay before the profile [s]")
    duration_s: float | None = Field(
        None, gt=0.0, le=3600.0, description="profile length [s] (None: for ever; chirp: 10 s)"
    )
    pulse_width_s: float = Field(0.05, gt=0.0, le=60.0, description="pulse length [s]")
    f0_hz: float = Field(0.5, gt=0.0, le=1000.0, description="chirp start frequency [Hz]")
    f1_hz: float = Field(25.0, gt=0.0, le=1000.0, description="chirp end frequency [Hz]")
    frequencies_hz: tuple[float, ...] = Field(
        (1.0, 2.0, 3.0, 5.0, 8.0, 10.0, 15.0, 20.0),
        min_length=1,
        max_length=64,
        description="multisine frequencies [Hz]",
    )

    @model_validator(mode="after")
    def _check_frequencies(self) -> OpenLoopGains:
        for f in self.frequencies_hz:
            if not (math.isfinite(f) and 0 < f <= 1000.0):
                raise ValueError(f"frequencies_hz must be in (0, 1000] Hz, got {f}")
        if len(set(self.frequencies_hz)) != len(self.frequencies_hz):
            raise ValueError("frequencies_hz must be distinct")
        return self


@register
class OpenLoop(Controller):
    name: ClassVar[str] = "open_loop"
    description: ClassVar[str] = "torque profile (constant, pulse, chirp, multisine), no feedback"
    Gains: ClassVar[type[Gains]] = OpenLoopGains
    follows_reference: ClassVar[bool] = False

    def _apply_gains(self) -> None:
        g = self.gains
        assert isinstance(g, OpenLoopGains)
        nyquist = 0.5 / self.dt
        used = (g.f0_hz, g.f1_hz) if g.profile == "chirp" else ()
        used += g.frequencies_hz if g.profile == "multisine" else ()
        for f in used:
            if f >= nyquist:
                raise ValueError(f"frequency {f} Hz must be below half the loop rate {nyquist} Hz")
        self._g = g
        self._amp = g.amplitude
        self._start = g.start_s
        if g.profile == "chirp":
            self._length = g.duration_s if g.duration_s is not None else 10.0
        elif g.profile == "pulse":
            self._length = g.pulse_width_s
        else:
            self._length = math.inf if g.duration_s is None else g.duration_s
        self._sweep = (g.f1_hz - g.f0_hz) / self._length if g.profile == "chirp" else 0.0
        f = np.asarray(g.frequencies_hz, dtype=float)
        k = np.arange(1, f.size + 1)
        self._w = 2.0 * math.pi * f
        self._phi = -math.pi * k * (k - 1) / f.size
        # Peak of the unit-component sum over a long dense grid (not the real-time path).
        span = 20.0 / float(f.min())
        n_grid = int(min(100_000, max(1_000, span * float(f.max()) * 8)))
        grid = np.linspace(0.0, span, n_grid)
        peak = float(np.max(np.abs(np.sin(np.outer(grid, self._w) + self._phi).sum(axis=1))))
        self._ms_scale = 1.0 / peak if peak > 0 else 0.0
        self._components = tuple(zip(self._w.tolist(), self._phi.tolist(), strict=True))

    def reset(self) -> None:
        self._t0: float | None = None

    def profile_torque(self, tau: float) -> float:
        """The profile [N m] at local time ``tau`` [s] (after ``start_s``)."""
        # 1 ns slack: t − t₀ accumulates rounding, a 50 ms pulse must stay 50 samples at 1 kHz.
        if tau < -1e-9 or tau >= self._length - 1e-9:
            return 0.0
        kind = self._g.profile
        if kind in ("constant", "pulse"):
            return self._amp
        if kind == "chirp":
            arg = 2.0 * math.pi * (self._g.f0_hz * tau + 0.5 * self._sweep * tau * tau)
            return self._amp * math.sin(arg)
        total = 0.0
        for w, phi in self._components:
            total += math.sin(w * tau + phi)
        return self._amp * self._ms_scale * total

    def update(self, m: Measurement, ref: RefSample) -> float:
        """Torque [N m] of the profile at this cycle. Real-time path."""
        if self._t0 is None:
            self._t0 = m.t
        return self.profile_torque(m.t - self._t0 - self._start)

    def bumpless_from(self, m: Measurement, ref: RefSample, torque: float) -> None:
        """A profile restarts at the switch (t₀ = now); it does not continue any torque."""
        self._t0 = None

    def linear_form(self, estimator: Any = None) -> LinearForm:
        """No feedback: the profile is exogenous, so the linear map from (θ, ε…, θ_d) is 0."""
        inputs = input_names(len(self.model.params.gauge_positions))
        return static_form(np.zeros((1, len(inputs))), inputs, ("torque",))
