"""Reference trajectories: pure functions of time returning value, rate and acceleration.

Every reference is an immutable object whose ``evaluate(t)`` (also ``ref(t)``) returns a
:class:`~controlcore.signals.RefSample` — value [rad], rate [rad/s], acceleration [rad/s²] — and
depends on nothing but ``t`` [s]: no hidden state, so the same reference can be sampled by the
control loop, a plot and a test in any order.

Common parameters (validated on construction):

- ``amplitude`` [rad]: finite, ``|amplitude| <= MAX_AMPLITUDE_RAD`` (2π);
- ``offset`` [rad]: the value before ``start`` (and the centre of periodic signals), same bound;
- ``start`` [s]: time at which the move or the waveform begins, ``>= 0``;
- ``duration`` [s]: length of the move (ramp, minimum-jerk, chirp sweep) or, for periodic
  signals, how long they run (``None``: for ever); outside ``[start, start + duration)`` a
  periodic signal sits at ``offset``;
- ``frequency_hz`` [Hz]: ``0 < f < loop_rate_hz / 2`` (``loop_rate_hz`` defaults to 1000 Hz, the
  loop's rate), so the loop can represent the signal.

Classes: :class:`Step`, :class:`Ramp` (constant velocity), :class:`Trapezoid` (velocity- and
acceleration-limited), :class:`Sine`, :class:`Square`, :class:`Chirp` (linear sweep),
:class:`MinimumJerk`, :class:`Sampled` (user waveform) and :class:`Shaped` (any reference through
an input shaper, see :mod:`controlcore.shaping`).

For the API and the web form, :data:`ReferenceSpec` is a pydantic discriminated union on
``kind`` (the kinds: :data:`REFERENCE_KINDS`, the one list); each spec's ``.build()`` makes its
reference, :func:`parse_reference_spec` validates a plain dict and :func:`make_reference` does
both. Every spec has a ``shaper`` field (``controlcore.shaping.ShaperKind``: ``"none"``,
``"zv"``, ``"zvd"``, and the robust ``"zvdd"`` and ``"ei"``) that wraps the reference in an
input shaper designed on the closed loop's first flexible mode when ``build`` is given the
controller, else on the model's first system mode, or from ``shaper_frequency_hz`` and
``shaper_damping`` when given. This module imports
``controlcore.shaping``, never the other way round.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Literal, get_args

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_validator

from .controllers.base import Controller
from .model import FlexLinkModel
from .shaping import Shaper, ShaperKind, shaper_from_model
from .signals import RefSample

__all__ = [
    "MAX_AMPLITUDE_RAD",
    "DEFAULT_LOOP_RATE_HZ",
    "Reference",
    "Step",
    "Ramp",
    "Trapezoid",
    "Sine",
    "Square",
    "Chirp",
    "MinimumJerk",
    "Sampled",
    "Shaped",
    "ReferenceSpec",
    "StepSpec",
    "RampSpec",
    "TrapezoidSpec",
    "SineSpec",
    "SquareSpec",
    "ChirpSpec",
    "MinimumJerkSpec",
    "SampledSpec",
    "REFERENCE_KINDS",
    "parse_reference_spec",
    "make_reference",
    "reference_schema",
]

FloatArray = npt.NDArray[np.float64]

#: Largest |amplitude| and |offset| a reference may ask for [rad] (one turn).
MAX_AMPLITUDE_RAD = 2.0 * math.pi
#: The control loop's default rate [Hz]; reference frequencies must stay below half of it.
DEFAULT_LOOP_RATE_HZ = 1000.0
_MAX_DURATION_S = 24 * 3600.0


# --- validation helpers -----------------------------------------------------------------
def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _angle(name: str, value: float) -> float:
    v = _finite(name, value)
    if abs(v) > MAX_AMPLITUDE_RAD:
        raise ValueError(f"|{name}| must be <= {MAX_AMPLITUDE_RAD:.6g} rad (2π), got {v}")
    return v


#: Smallest duration, rate or frequency a reference accepts: far below a loop period, and far
#: above the denormals whose squares underflow to 0 (a "positive" 5e-324 s divided by zero).
_MIN_POSITIVE = 1e-6


def _positive(name: str, value: float, upper: float = _MAX_DURATION_S) -> float:
    v = _finite(name, value)
    if not _MIN_POSITIVE <= v <= upper:
        raise ValueError(f"{name} must be in [{_MIN_POSITIVE:g}, {upper:g}], got {v}")
    return v


def _start(value: float) -> float:
    v = _finite("start", value)
    if not 0 <= v <= _MAX_DURATION_S:
        raise ValueError(f"start must be in [0, {_MAX_DURATION_S:g}] s, got {v}")
    return v


def _frequency(name: str, value: float, loop_rate_hz: float) -> float:
    v = _finite(name, value)
    nyquist = 0.5 * _positive("loop_rate_hz", loop_rate_hz, 1e6)
    if not 0 < v < nyquist:
        raise ValueError(
            f"{name} must be in (0, {nyquist:g}) Hz, below half the loop rate; got {v}"
        )
    return v


# --- base ---------------------------------------------------------------------------------
class Reference(abc.ABC):
    """A reference r(t) with its first two derivatives; a pure function of time.

    Subclasses implement :meth:`_shape` on the local time ``τ = t − start`` (``τ >= 0``); before
    ``start`` the reference holds ``offset`` at rest. ``kind`` names the reference in specs.
    """

    kind: str = "reference"

    def __init__(self, *, offset: float = 0.0, start: float = 0.0) -> None:
        self.offset = _angle("offset", offset)
        self.start = _start(start)

    def evaluate(self, t: float) -> RefSample:
        """Value [rad], rate [rad/s] and acceleration [rad/s²] at time ``t`` [s]."""
        tau = t - self.start
        if tau < 0.0:
            return RefSample(self.offset, 0.0, 0.0)
        value, rate, accel = self._shape(tau)
        return RefSample(self.offset + value, rate, accel)

    def __call__(self, t: float) -> RefSample:
        return self.evaluate(t)

    def sample(self, t: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Vectorised convenience for plots and tests: (value, rate, accel) arrays over ``t``."""
        ts = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((3, ts.size))
        for k, tk in enumerate(ts):
            s = self.evaluate(float(tk))
            out[0, k], out[1, k], out[2, k] = s.value, s.rate, s.accel
        return out[0], out[1], out[2]

    @property
    def end_time(self) -> float:
        """Time [s] after which the reference is constant (``inf`` for an endless signal)."""
        return self.start

    @abc.abstractmethod
    def _shape(self, tau: float) -> tuple[float, float, float]:
        """(value − offset, rate, accel) at local time ``tau >= 0``."""

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({fields})"


class Step(Reference):
    """A step of ``amplitude`` [rad] at ``start`` [s] from ``offset``."""

    kind = "step"

    def __init__(self, amplitude: float, *, offset: float = 0.0, start: float = 0.0) -> None:
        super().__init__(offset=offset, start=start)
        self.amplitude = _angle("amplitude", amplitude)

    def _shape(self, tau: float) -> tuple[float, float, float]:
        return self.amplitude, 0.0, 0.0


class Trapezoid(Reference):
    """A rest-to-rest move of ``amplitude`` [rad] limited in velocity and acceleration.

    The profile accelerates at ``max_acceleration`` [rad/s²] to ``max_velocity`` [rad/s],
    cruises, and decelerates symmetrically; when the move is too short to reach the velocity
    limit it is triangular. ``max_acceleration=math.inf`` gives a constant-velocity ramp.
    """

    kind = "trapezoid"

    def __init__(
        self,
        amplitude: float,
        max_velocity: float,
        max_acceleration: float = math.inf,
        *,
        offset: float = 0.0,
        start: float = 0.0,
    ) -> None:
        super().__init__(offset=offset, start=start)
        self.amplitude = _angle("amplitude", amplitude)
        self.max_velocity = _positive("max_velocity", max_velocity, 1e4)
        if isinstance(max_acceleration, int | float) and max_acceleration == math.inf:
            self.max_acceleration = math.inf
        else:
            self.max_acceleration = _positive("max_acceleration", max_acceleration, 1e7)
        dist = abs(self.amplitude)
        vmax, amax = self.max_velocity, self.max_acceleration
        if math.isinf(amax):
            t_acc, v_peak = 0.0, vmax
            t_cruise = dist / vmax
        elif dist >= vmax * vmax / amax:
            t_acc, v_peak = vmax / amax, vmax
            t_cruise = (dist - vmax * t_acc) / vmax
        else:
            t_acc = math.sqrt(dist / amax)
            v_peak, t_cruise = amax * t_acc, 0.0
        self._sign = 1.0 if self.amplitude >= 0 else -1.0
        self._t_acc = t_acc
        self._t_cruise = t_cruise
        self._v_peak = v_peak
        self.duration = 2.0 * t_acc + t_cruise

    @property
    def end_time(self) -> float:
        return self.start + self.duration

    def _shape(self, tau: float) -> tuple[float, float, float]:
        s, ta, tc, v = self._sign, self._t_acc, self._t_cruise, self._v_peak
        a = 0.0 if ta == 0.0 else v / ta
        if tau >= self.duration:
            return self.amplitude, 0.0, 0.0
        if tau < ta:
            return s * 0.5 * a * tau * tau, s * a * tau, s * a
        d_acc = 0.5 * a * ta * ta
        if tau < ta + tc:
            return s * (d_acc + v * (tau - ta)), s * v, 0.0
        td = tau - ta - tc
        pos = d_acc + v * tc + v * td - 0.5 * a * td * td
        return s * pos, s * (v - a * td), -s * a


class Ramp(Reference):
    """A constant-velocity ramp of ``amplitude`` [rad] over ``duration`` [s] (the rate jumps)."""

    kind = "ramp"

    def __init__(
        self, amplitude: float, duration: float, *, offset: float = 0.0, start: float = 0.0
    ) -> None:
        super().__init__(offset=offset, start=start)
        self.amplitude = _angle("amplitude", amplitude)
        self.duration = _positive("duration", duration)
        self._rate = self.amplitude / self.duration

    @property
    def end_time(self) -> float:
        return self.start + self.duration

    def _shape(self, tau: float) -> tuple[float, float, float]:
        if tau >= self.duration:
            return self.amplitude, 0.0, 0.0
        return self._rate * tau, self._rate, 0.0


class _Windowed(Reference):
    """A signal active on [start, start + duration); ``duration=None`` means for ever."""

    def __init__(
        self, *, offset: float = 0.0, start: float = 0.0, duration: float | None = None
    ) -> None:
        super().__init__(offset=offset, start=start)
        self.duration = None if duration is None else _positive("duration", duration)

    @property
    def end_time(self) -> float:
        return math.inf if self.duration is None else self.start + self.duration

    def evaluate(self, t: float) -> RefSample:
        if self.duration is not None and t - self.start >= self.duration:
            return RefSample(self.offset, 0.0, 0.0)
        return super().evaluate(t)


class Sine(_Windowed):
    """offset + amplitude·sin(2π f τ + phase), τ = t − start [rad]."""

    kind = "sine"

    def __init__(
        self,
        amplitude: float,
        frequency_hz: float,
        *,
        phase: float = 0.0,
        offset: float = 0.0,
        start: float = 0.0,
        duration: float | None = None,
        loop_rate_hz: float = DEFAULT_LOOP_RATE_HZ,
    ) -> None:
        super().__init__(offset=offset, start=start, duration=duration)
        self.amplitude = _angle("amplitude", amplitude)
        self.frequency_hz = _frequency("frequency_hz", frequency_hz, loop_rate_hz)
        self.phase = _finite("phase", phase)
        self._w = 2.0 * math.pi * self.frequency_hz

    def _shape(self, tau: float) -> tuple[float, float, float]:
        a, w = self.amplitude, self._w
        arg = w * tau + self.phase
        s, c = math.sin(arg), math.cos(arg)
        return a * s, a * w * c, -a * w * w * s


class Square(_Windowed):
    """offset ± amplitude, +amplitude on the first half period (rate and accel are 0)."""

    kind = "square"

    def __init__(
        self,
        amplitude: float,
        frequency_hz: float,
        *,
        offset: float = 0.0,
        start: float = 0.0,
        duration: float | None = None,
        loop_rate_hz: float = DEFAULT_LOOP_RATE_HZ,
    ) -> None:
        super().__init__(offset=offset, start=start, duration=duration)
        self.amplitude = _angle("amplitude", amplitude)
        self.frequency_hz = _frequency("frequency_hz", frequency_hz, loop_rate_hz)

    def _shape(self, tau: float) -> tuple[float, float, float]:
        frac = (tau * self.frequency_hz) % 1.0
        return (self.amplitude if frac < 0.5 else -self.amplitude), 0.0, 0.0


class Chirp(_Windowed):
    """Linear sweep amplitude·sin(2π(f0 τ + (f1 − f0) τ²/(2T))) over ``duration`` T [s]."""

    kind = "chirp"

    def __init__(
        self,
        amplitude: float,
        f0_hz: float,
        f1_hz: float,
        duration: float,
        *,
        offset: float = 0.0,
        start: float = 0.0,
        loop_rate_hz: float = DEFAULT_LOOP_RATE_HZ,
    ) -> None:
        super().__init__(offset=offset, start=start, duration=duration)
        self.amplitude = _angle("amplitude", amplitude)
        self.f0_hz = _frequency("f0_hz", f0_hz, loop_rate_hz)
        self.f1_hz = _frequency("f1_hz", f1_hz, loop_rate_hz)
        assert self.duration is not None
        self._k = (self.f1_hz - self.f0_hz) / self.duration  # [Hz/s]

    def _shape(self, tau: float) -> tuple[float, float, float]:
        a, f0, k = self.amplitude, self.f0_hz, self._k
        two_pi = 2.0 * math.pi
        arg = two_pi * (f0 * tau + 0.5 * k * tau * tau)
        w = two_pi * (f0 + k * tau)  # instantaneous frequency [rad/s]
        s, c = math.sin(arg), math.cos(arg)
        return a * s, a * w * c, a * (two_pi * k * c - w * w * s)


class MinimumJerk(Reference):
    """Rest-to-rest move of ``amplitude`` [rad] over ``duration`` [s]: 10σ³ − 15σ⁴ + 6σ⁵."""

    kind = "minimum_jerk"

    def __init__(
        self, amplitude: float, duration: float, *, offset: float = 0.0, start: float = 0.0
    ) -> None:
        super().__init__(offset=offset, start=start)
        self.amplitude = _angle("amplitude", amplitude)
        self.duration = _positive("duration", duration)

    @property
    def end_time(self) -> float:
        return self.start + self.duration

    def _shape(self, tau: float) -> tuple[float, float, float]:
        T, a = self.duration, self.amplitude
        if tau >= T:
            return a, 0.0, 0.0
        s = tau / T
        s2, s3 = s * s, s * s * s
        pos = s3 * (10.0 - 15.0 * s + 6.0 * s2)
        vel = 30.0 * s2 * (1.0 - 2.0 * s + s2) / T
        acc = 60.0 * s * (1.0 - 3.0 * s + 2.0 * s2) / (T * T)
        return a * pos, a * vel, a * acc


class Sampled(Reference):
    """A user waveform: samples (times [s] from ``start``, values [rad] about ``offset``).

    ``method="linear"`` interpolates linearly, with rate and acceleration from central finite
    differences of the samples (interpolated in turn); ``method="spline"`` uses a cubic spline
    (natural ends) and its analytic derivatives. Before the first sample the value is the first
    sample's; after the last one it holds the last value at rest.
    """

    kind = "sampled"

    def __init__(
        self,
        times: Sequence[float] | npt.ArrayLike,
        values: Sequence[float] | npt.ArrayLike,
        *,
        method: Literal["linear", "spline"] = "linear",
        offset: float = 0.0,
        start: float = 0.0,
    ) -> None:
        super().__init__(offset=offset, start=start)
        t = np.asarray(times, dtype=float)
        v = np.asarray(values, dtype=float)
        if t.ndim != 1 or v.ndim != 1 or t.size != v.size:
            raise ValueError(
                f"times and values must be 1-D of equal length, got {t.shape} and {v.shape}"
            )
        if t.size < 2:
            raise ValueError("a sampled reference needs at least 2 samples")
        if t.size > 1_000_000:
            raise ValueError("a sampled reference holds at most 1e6 samples")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            raise ValueError("times and values must be finite")
        if np.any(np.diff(t) <= 0):
            raise ValueError("times must be strictly increasing")
        if t[0] < 0:
            raise ValueError("times must be >= 0 (relative to start)")
        if np.max(np.abs(v)) > MAX_AMPLITUDE_RAD:
            raise ValueError(f"|values| must be <= {MAX_AMPLITUDE_RAD:.6g} rad (2π)")
        if method not in ("linear", "spline"):
            raise ValueError(f"method must be 'linear' or 'spline', got {method!r}")
        self.method = method
        self.times = t
        self.values = v
        if method == "spline":
            from scipy.interpolate import CubicSpline

            self._spline = CubicSpline(t, v, bc_type="natural")
            self._d1 = self._spline.derivative(1)
            self._d2 = self._spline.derivative(2)
        else:
            self._rate = np.gradient(v, t)
            self._accel = np.gradient(self._rate, t)

    @property
    def end_time(self) -> float:
        return self.start + float(self.times[-1])

    def _shape(self, tau: float) -> tuple[float, float, float]:
        t = self.times
        if tau <= t[0]:
            return float(self.values[0]), 0.0, 0.0
        if tau >= t[-1]:
            return float(self.values[-1]), 0.0, 0.0
        if self.method == "spline":
            return float(self._spline(tau)), float(self._d1(tau)), float(self._d2(tau))
        return (
            float(np.interp(tau, t, self.values)),
            float(np.interp(tau, t, self._rate)),
            float(np.interp(tau, t, self._accel)),
        )


class Shaped(Reference):
    """A reference through an input shaper: r_s(t) = Σⱼ Aⱼ · r(t − tⱼ).

    Each impulse delays the whole base reference (its offset included), so value, rate and
    acceleration stay consistent and the amplitudes' unit sum keeps the final value.
    """

    kind = "shaped"

    def __init__(self, base: Reference, shaper: Shaper) -> None:
        super().__init__(offset=base.offset, start=base.start)
        self.base = base
        self.shaper = shaper
        self._pairs = tuple(
            zip(
                (float(x) for x in shaper.times),
                (float(a) for a in shaper.amplitudes),
                strict=True,
            )
        )

    @property
    def end_time(self) -> float:
        return self.base.end_time + float(self.shaper.times[-1])

    def evaluate(self, t: float) -> RefSample:
        v = r = a = 0.0
        ev = self.base.evaluate
        for tj, aj in self._pairs:
            s = ev(t - tj)
            v += aj * s.value
            r += aj * s.rate
            a += aj * s.accel
        return RefSample(v, r, a)

    def _shape(self, tau: float) -> tuple[float, float, float]:  # pragma: no cover - unused
        s = self.evaluate(tau + self.start)
        return s.value - self.offset, s.rate, s.accel


# --- API specs ----------------------------------------------------------------------------
_Amplitude = Annotated[
    float, Field(ge=-MAX_AMPLITUDE_RAD, le=MAX_AMPLITUDE_RAD, description="[rad]")
]
_Offset = Annotated[float, Field(ge=-MAX_AMPLITUDE_RAD, le=MAX_AMPLITUDE_RAD, description="[rad]")]
_Start = Annotated[float, Field(ge=0.0, le=_MAX_DURATION_S, description="start time [s]")]
_Duration = Annotated[float, Field(ge=_MIN_POSITIVE, le=_MAX_DURATION_S, description="[s]")]
_Frequency = Annotated[float, Field(ge=_MIN_POSITIVE, description="[Hz], below half the loop rate")]


class _SpecBase(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    offset: _Offset = 0.0
    start: _Start = 0.0
    shaper: ShaperKind = Field(
        "none",
        description="input shaper on the closed loop's first flexible mode: none, zv, zvd, "
        "zvdd or ei (the last two tolerate a larger frequency error, e.g. an unknown payload)",
    )
    shaper_frequency_hz: float | None = Field(
        None,
        ge=_MIN_POSITIVE,
        le=500.0,
        description="shaper design frequency [Hz] (None: from the model)",
    )
    shaper_damping: float | None = Field(
        None, ge=0.0, lt=1.0, description="shaper design damping ratio [-] (None: from the model)"
    )

    def build(
        self,
        model: FlexLinkModel | None = None,
        *,
        loop_rate_hz: float = DEFAULT_LOOP_RATE_HZ,
        controller: Controller | None = None,
        delay_s: float = 0.0,
    ) -> Reference:
        """The reference this spec describes, through its shaper when it names one.

        ``model`` and ``controller`` are only needed for a shaper without an explicit
        frequency and damping: with the controller that will run the move (and the rig's
        ``delay_s`` [s]) the shaper is designed on that closed loop's first flexible mode,
        with ``model`` as the plant (give the rig's, e.g. 5 modes); without one on the
        model's hub-free mode (default model: the paper rig, 3 modes). Raises ``ValueError``
        for values the reference classes refuse (e.g. a frequency above half
        ``loop_rate_hz``).
        """
        ref = self._make({"offset": self.offset, "start": self.start}, loop_rate_hz)
        if self.shaper == "none":
            return ref
        hz = self.shaper_frequency_hz
        omega = None if hz is None else 2.0 * math.pi * hz
        shaper = shaper_from_model(
            model, self.shaper, omega=omega, zeta=self.shaper_damping,
            controller=controller, rate_hz=loop_rate_hz, delay_s=delay_s,
        )  # fmt: skip
        return Shaped(ref, shaper)

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        raise NotImplementedError


class StepSpec(_SpecBase):
    """A step of ``amplitude`` [rad] at ``start``."""

    kind: Literal["step"] = "step"
    amplitude: _Amplitude

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        return Step(self.amplitude, **common)


class _MoveSpec(_SpecBase):
    """A rest-to-rest move of ``amplitude`` [rad] over ``duration`` [s] by ``_move``."""

    _move: ClassVar[type[Ramp] | type[MinimumJerk]]
    amplitude: _Amplitude
    duration: _Duration = 1.0

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        return self._move(self.amplitude, self.duration, **common)


class RampSpec(_MoveSpec):
    """A constant-velocity ramp of ``amplitude`` [rad] over ``duration`` [s]."""

    _move = Ramp
    kind: Literal["ramp"] = "ramp"


class TrapezoidSpec(_SpecBase):
    """A velocity- and acceleration-limited move of ``amplitude`` [rad]."""

    kind: Literal["trapezoid"] = "trapezoid"
    amplitude: _Amplitude
    max_velocity: float = Field(2.0, ge=_MIN_POSITIVE, le=1e4, description="[rad/s]")
    max_acceleration: float = Field(10.0, ge=_MIN_POSITIVE, le=1e7, description="[rad/s^2]")

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        return Trapezoid(self.amplitude, self.max_velocity, self.max_acceleration, **common)


class SineSpec(_SpecBase):
    """offset + amplitude·sin(2π f (t − start) + phase)."""

    kind: Literal["sine"] = "sine"
    amplitude: _Amplitude
    frequency_hz: _Frequency
    phase: float = Field(0.0, ge=-2 * math.pi, le=2 * math.pi, description="[rad]")
    duration: _Duration | None = None

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        return Sine(
            self.amplitude,
            self.frequency_hz,
            phase=self.phase,
            duration=self.duration,
            loop_rate_hz=loop_rate_hz,
            **common,
        )


class SquareSpec(_SpecBase):
    """offset ± amplitude at ``frequency_hz``."""

    kind: Literal["square"] = "square"
    amplitude: _Amplitude
    frequency_hz: _Frequency
    duration: _Duration | None = None

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        return Square(
            self.amplitude,
            self.frequency_hz,
            duration=self.duration,
            loop_rate_hz=loop_rate_hz,
            **common,
        )


class ChirpSpec(_SpecBase):
    """Linear sweep from ``f0_hz`` to ``f1_hz`` over ``duration``."""

    kind: Literal["chirp"] = "chirp"
    amplitude: _Amplitude
    f0_hz: _Frequency = 0.1
    f1_hz: _Frequency = 10.0
    duration: _Duration = 20.0

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        return Chirp(
            self.amplitude,
            self.f0_hz,
            self.f1_hz,
            self.duration,
            loop_rate_hz=loop_rate_hz,
            **common,
        )


class MinimumJerkSpec(_MoveSpec):
    """Minimum-jerk rest-to-rest move of ``amplitude`` over ``duration``."""

    _move = MinimumJerk
    kind: Literal["minimum_jerk"] = "minimum_jerk"


class SampledSpec(_SpecBase):
    """A user waveform: ``times`` [s] from ``start`` and ``values`` [rad]."""

    kind: Literal["sampled"] = "sampled"
    times: list[float] = Field(min_length=2, max_length=1_000_000)
    values: list[float] = Field(min_length=2, max_length=1_000_000)
    method: Literal["linear", "spline"] = "linear"

    @model_validator(mode="after")
    def _same_length(self) -> SampledSpec:
        if len(self.times) != len(self.values):
            raise ValueError("times and values must have the same length")
        return self

    def _make(self, common: dict[str, float], loop_rate_hz: float) -> Reference:
        return Sampled(self.times, self.values, method=self.method, **common)


_SPEC_CLASSES = (
    StepSpec,
    RampSpec,
    TrapezoidSpec,
    SineSpec,
    SquareSpec,
    ChirpSpec,
    MinimumJerkSpec,
    SampledSpec,
)
#: Every reference kind a spec may name, in one place (read off the spec classes).
REFERENCE_KINDS: tuple[str, ...] = tuple(
    get_args(c.model_fields["kind"].annotation)[0] for c in _SPEC_CLASSES
)

ReferenceSpec = Annotated[
    StepSpec
    | RampSpec
    | TrapezoidSpec
    | SineSpec
    | SquareSpec
    | ChirpSpec
    | MinimumJerkSpec
    | SampledSpec,
    Field(discriminator="kind"),
]
"""A reference spec: a pydantic discriminated union on ``kind``; ``.build()`` makes it."""
_SPEC_ADAPTER: TypeAdapter[Any] = TypeAdapter(ReferenceSpec)


def reference_schema() -> dict[str, Any]:
    """JSON schema of :data:`ReferenceSpec` (for the API and the web form)."""
    return _SPEC_ADAPTER.json_schema()


def parse_reference_spec(spec: dict[str, Any] | BaseModel) -> _SpecBase:
    """A validated spec model from a dict (or another spec model). Raises ValidationError."""
    if isinstance(spec, _SpecBase):
        return spec
    return _SPEC_ADAPTER.validate_python(spec if isinstance(spec, dict) else spec.model_dump())


def make_reference(
    spec: dict[str, Any] | BaseModel,
    model: FlexLinkModel | None = None,
    *,
    loop_rate_hz: float = DEFAULT_LOOP_RATE_HZ,
) -> Reference:
    """Build a reference from a spec (a :data:`ReferenceSpec` model or a plain dict).

    Same as ``parse_reference_spec(spec).build(model, loop_rate_hz=...)``. Raises
    ``pydantic.ValidationError`` for a malformed spec and ``ValueError`` for values the
    reference classes refuse (e.g. a frequency above half ``loop_rate_hz``).
    """
    return parse_reference_spec(spec).build(model, loop_rate_hz=loop_rate_hz)
