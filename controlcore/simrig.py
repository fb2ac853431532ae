"""The simulated rig: the controlcore plant behind the same backend contract as a physical rig.

Inside: an exact-ZOH plant of the coupled model, an encoder and strain-gauge chain
(``controlcore.sensors``: encoder counts, gauge noise, ADC range and bits, optionally a
first-order anti-alias filter on each gauge channel), and an actuator model — a torque-mode
amplifier with saturation, transport delay, Coulomb friction on the hub, gear backlash between
the motor shaft (where the encoder sits) and the hub, and optionally a motor with a current
loop (torque constant, current-loop bandwidth, voltage limit with back-EMF).

Transport delay D [s], any value: with D = n·dt + f (0 <= f < dt) the command written at t_k
reaches the hub at t_k + D, so over one period the hub sees the older command for f and the
newer one for dt − f. The step is split there exactly (two exponentials):

    x[k+1] = Φ x[k] + Γ_a u[k−n−1] + Γ_b u[k−n],  Γ_a = e^{A(dt−f)} Γ(f),  Γ_b = Γ(dt − f)

(``controlcore.plant.split_gammas``), so 0.5 ms of delay acts as 0.5 ms, not as 0 or 1 ms.

Anti-alias filter (``gauge_filter_hz``): each gauge voltage passes a first-order low-pass
before the ADC samples it. Its state is appended to the plant's and discretised with it, so
the filter sees the strain's continuous path within the period, not a sampled copy.

Motor (``motor``, off by default: an ideal torque amplifier): the current loop is first order
with bandwidth ω_c, its set-point τ/K_t clipped to what the voltage limit allows against the
back-EMF, (±V_max − K_t·θ̇)/R; the torque over a period is K_t times the mean current.

Backlash model (width b [rad]): the motor shaft sits at θ_motor = θ_hub + s·b/2 where s = ±1
is the contact side, which follows the sign of the applied torque. After a sign change the rotor
crosses the gap (time √(2·b·J_m/|τ|) for a rotor inertia J_m), during which no torque reaches
the hub. So the encoder reads a position off by ±b/2 and the hub sees torque gaps at reversals:
the paper's explanation of its 0.015 rad tracking error.

Clocks: ``clock="virtual"`` advances one period per ``advance(dt)``, so an offline run is
exactly reproducible and as fast as the machine allows. ``clock="realtime"`` moves in lockstep
with the loop: every ``read()`` after the first advances the plant by one period (the torque
written in between acts for exactly that period), and the loop paces itself against
``now()`` (the wall clock). A loaded machine thus slows simulated time instead of replaying a
stall with an old torque; ``realtime_factor`` (plant time / wall time over the last second)
says by how much.

``SimRigConfig`` is the one description of a simulated rig (what the server edits, what an
experiment spec names): ``.build(rate_hz, clock)``, ``.updated(changes)``, ``.from_rig(rig)``.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_serializer,
    field_validator,
)

from .backend import BackendStateError, Capabilities, HardwareBackend
from .model import FlexLinkModel
from .params import FlexLinkParams
from .plant import discretize, split_gammas
from .sensors import Encoder, StrainGauges, saturate
from .signals import DeviceStatus, Reading

__all__ = [
    "SimRig",
    "ActuatorOptions",
    "MotorOptions",
    "SimRigConfig",
    "SimRigConfigError",
    "DEFAULT_TRANSPORT_DELAY_S",
]

FloatArray = npt.NDArray[np.float64]
Clock = Literal["realtime", "virtual"]
_MAX_DELAY_S = 0.1
#: Transport delay of the default simulated rig (``SimRigConfig()``: the lab's sim backend,
#: experiments, presets) [s]: 1 ms, issue 12's figure for our serial DAQ path until
#: bench_serial measures it (bench/RESULTS.md: 0.39 ms p50 / 1.2 ms p99 per cycle). The
#: default gains hold there (issue 12 targets met at 0/1/2 ms); the paper-faithful presets
#: do not. ``SimRig(...)``'s keywords and ``ActuatorOptions()`` stay ideal (delay 0).
DEFAULT_TRANSPORT_DELAY_S = 1e-3


def _check_nonneg(obj: object, names: tuple[str, ...]) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


@dataclass(frozen=True)
class ActuatorOptions:
    """Non-idealities of the simulated drive train (all off by default)."""

    backlash_rad: float = 0.0  # [rad] gear play between motor shaft and hub
    rotor_inertia: float = 1e-5  # [kg m^2] motor rotor, sets the gap-crossing time
    coulomb_friction_nm: float = 0.0  # [N m] hub dry friction
    coulomb_velocity_rad_s: float = 1e-3  # [rad/s] smoothing band of the friction sign
    delay_s: float = 0.0  # [s] transport delay of the torque command, any value

    def __post_init__(self) -> None:
        _check_nonneg(self, ("backlash_rad", "rotor_inertia", "coulomb_friction_nm", "delay_s"))
        if not self.coulomb_velocity_rad_s > 0:
            raise ValueError("coulomb_velocity_rad_s must be > 0")
        if self.backlash_rad > 0.5:
            raise ValueError("backlash_rad must be <= 0.5 rad")
        if self.delay_s > _MAX_DELAY_S:
            raise ValueError(f"delay_s must be <= {_MAX_DELAY_S} s")


@dataclass(frozen=True)
class MotorOptions:
    """A DC motor on a current-mode amplifier (the defaults: a small lab servo motor)."""

    torque_constant_nm_per_a: float = 0.5  # [N m/A] K_t (also the back-EMF constant, SI)
    current_bandwidth_hz: float = 1000.0  # [Hz] closed current loop, first order
    voltage_limit_v: float = 48.0  # [V] supply
    resistance_ohm: float = 2.0  # [Ω] winding

    def __post_init__(self) -> None:
        _check_nonneg(self, tuple(f.name for f in dataclasses.fields(self)))
        for f in dataclasses.fields(self):
            if not getattr(self, f.name) > 0:
                raise ValueError(f"{f.name} must be > 0")

    def current_limits(self, rate_rad_s: float) -> tuple[float, float]:
        """[A] the current the voltage limit allows against the back-EMF at this speed."""
        emf = self.torque_constant_nm_per_a * rate_rad_s
        r = self.resistance_ohm
        return (-self.voltage_limit_v - emf) / r, (self.voltage_limit_v - emf) / r


class SimRigConfigError(ValueError):
    """A refused rig configuration; ``field`` names the offending field (dotted)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


_ACTUATOR_FIELDS = tuple(f.name for f in dataclasses.fields(ActuatorOptions))
_MOTOR_FIELDS = tuple(f.name for f in dataclasses.fields(MotorOptions))
_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(FlexLinkParams))
#: The rig's instruments: known to whoever designs on it, whatever they assume of the beam.
INSTRUMENT_FIELDS = (
    "gauge_positions",
    "gauge_factor",
    "bridge_excitation",
    "amplifier_gain",
    "adc_range",
    "adc_bits",
    "torque_limit",
    "encoder_counts_per_rev",
)


class SimRigConfig(BaseModel):
    """The simulated rig, one definition: plant parameters, sensor chain, actuator, seed.

    ``params`` holds every ``FlexLinkParams`` field (the paper rig by default); the encoder
    counts and the gauge ADC's range and bits live there (``encoder_counts_per_rev``,
    ``adc_bits``, ``adc_range``) because the design model and the capabilities read them too.
    JSON-ready through ``model_dump(mode="json")``.
    """

    model_config = ConfigDict(
        extra="forbid", frozen=True, allow_inf_nan=False, arbitrary_types_allowed=True
    )

    params: dict[str, Any] = Field(
        default_factory=lambda: FlexLinkParams.paper().to_dict(),
        description="FlexLinkParams of the simulated rig (SI; omitted fields: the paper rig)",
    )
    n_modes: int = Field(5, ge=1, le=20, description="flexible modes simulated")
    actuator: ActuatorOptions = Field(
        default_factory=lambda: ActuatorOptions(delay_s=DEFAULT_TRANSPORT_DELAY_S)
    )
    motor: MotorOptions | None = Field(None, description="motor + current loop (None: ideal)")
    gauge_noise_v: float = Field(0.0, ge=0.0, le=1.0, description="[V] rms noise per channel")
    gauge_offset_v: float = Field(0.0, ge=-10.0, le=10.0, description="[V] offset per channel")
    gauge_filter_hz: float | None = Field(
        None, gt=0.0, le=1e5, description="[Hz] first-order anti-alias filter (None: none)"
    )
    seed: int | None = Field(0, description="noise seed (None: fresh entropy)")
    design: str | dict[str, Any] = Field(
        "truth",
        description=(
            "what the controllers and observers are designed on: 'truth' (these params), "
            "'nominal' (the paper rig's beam and hub with this rig's instruments), or an "
            "object of FlexLinkParams fields over this rig's params"
        ),
    )

    @field_validator("params", mode="before")
    @classmethod
    def _params(cls, v: Any) -> dict[str, Any]:
        if isinstance(v, FlexLinkParams):
            return v.to_dict()
        if not isinstance(v, dict):
            raise ValueError("params must be an object of FlexLinkParams fields")
        unknown = sorted(set(v) - set(_PARAM_FIELDS))
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(unknown)}")
        full = {**FlexLinkParams.paper().to_dict(), **v}
        return FlexLinkParams.from_dict(full).to_dict()  # the physics class checks the values

    @field_validator("design", mode="before")
    @classmethod
    def _design(cls, v: Any) -> str | dict[str, Any]:
        if v is None:
            return "truth"
        if isinstance(v, str):
            if v not in ("truth", "nominal"):
                raise ValueError("design must be 'truth', 'nominal' or an object of rig fields")
            return v
        if not isinstance(v, dict):
            raise ValueError("design must be 'truth', 'nominal' or an object of rig fields")
        unknown = sorted(set(v) - set(_PARAM_FIELDS))
        if unknown:
            raise ValueError(f"unknown parameter(s) {', '.join(unknown)}")
        out = {k: tuple(x) if isinstance(x, list) else x for k, x in v.items()}
        FlexLinkParams.from_dict({**FlexLinkParams.paper().to_dict(), **out})  # check values
        return out

    @field_validator("actuator", mode="before")
    @classmethod
    def _actuator(cls, v: Any) -> ActuatorOptions:
        if isinstance(v, ActuatorOptions):
            return v
        if not isinstance(v, dict):
            raise ValueError("actuator must be an object")
        return ActuatorOptions(**v)

    @field_validator("motor", mode="before")
    @classmethod
    def _motor(cls, v: Any) -> MotorOptions | None:
        if v is None or isinstance(v, MotorOptions):
            return v
        if not isinstance(v, dict):
            raise ValueError("motor must be an object or null")
        return MotorOptions(**v)

    @field_serializer("actuator", "motor")
    def _dump_dataclass(self, v: Any) -> dict[str, Any] | None:
        return None if v is None else dataclasses.asdict(v)

    # --- building ------------------------------------------------------------------------
    @property
    def flexlink_params(self) -> FlexLinkParams:
        return FlexLinkParams.from_dict(dict(self.params))

    @property
    def design_params(self) -> FlexLinkParams:
        """What the design model assumes (``design``): the truth, the nominal rig, or edits.

        "nominal" keeps this rig's instruments (gauges, ADC, encoder, torque limit): a lab
        knows what it bought; the beam, hub and payload are the paper's.
        """
        truth = self.flexlink_params
        if self.design == "truth":
            return truth
        if self.design == "nominal":
            paper = FlexLinkParams.paper()
            return paper.replace(**{k: getattr(truth, k) for k in INSTRUMENT_FIELDS})
        assert isinstance(self.design, dict)
        return truth.replace(**self.design)

    def build(self, rate_hz: float = 1000.0, clock: Clock = "realtime", **kw: Any) -> SimRig:
        """A fresh (unconfigured) SimRig of this description at ``rate_hz`` [Hz]."""
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise SimRigConfigError(f"rate_hz must be finite and > 0, got {rate_hz}", "rate_hz")
        return SimRig(config=self, dt=1.0 / rate_hz, clock=clock, **kw)

    @classmethod
    def from_rig(cls, rig: SimRig) -> SimRigConfig:
        """The description a rig was built from."""
        return rig.config

    @classmethod
    def parse(cls, data: dict[str, Any] | SimRigConfig | None) -> SimRigConfig:
        """Validate ``data``; refusals raise SimRigConfigError naming the field."""
        if isinstance(data, SimRigConfig):
            return data
        try:
            return cls.model_validate(data or {})
        except ValidationError as exc:
            first = exc.errors()[0]
            field = ".".join(str(p) for p in first["loc"]) or None
            raise SimRigConfigError(f"{field}: {first['msg']}", field) from exc

    def updated(self, changes: dict[str, Any]) -> SimRigConfig:
        """A new config with flat ``changes`` applied (``None`` values are skipped).

        Keys: any FlexLinkParams field (``payload_mass``, ``encoder_counts_per_rev``,
        ``adc_bits``...), any ActuatorOptions field (``delay_s``, ``backlash_rad``...), the
        MotorOptions fields (setting one turns the motor model on), ``motor`` (an object; False
        turns the model off), ``gauge_filter_hz`` (0 turns the filter off), and this class's
        own fields. ``None`` means "keep" (ModelUpdate's omitted fields). Unknown keys and
        refused values raise SimRigConfigError naming the field.
        """
        data = self.model_dump()
        params, actuator = dict(data["params"]), dict(data["actuator"])
        motor = None if data["motor"] is None else dict(data["motor"])
        for key, value in changes.items():
            if value is None:
                continue
            if key in _PARAM_FIELDS:
                params[key] = tuple(value) if isinstance(value, list) else value
            elif key in _ACTUATOR_FIELDS:
                actuator[key] = value
            elif key in _MOTOR_FIELDS:
                motor = {**(motor or dataclasses.asdict(MotorOptions())), key: value}
            elif key == "motor":  # False: off; True: on (kept, or the default motor)
                if value is True:
                    motor = motor or dataclasses.asdict(MotorOptions())
                else:
                    motor = None if value is False else value
            elif key == "gauge_filter_hz" and value == 0:
                data[key] = None
            elif key in type(self).model_fields and key not in ("params", "actuator"):
                data[key] = value
            else:
                raise SimRigConfigError(f"unknown rig field {key!r}", key)
        data["params"], data["actuator"], data["motor"] = params, actuator, motor
        try:
            return type(self).model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            msg = str(first.get("ctx", {}).get("error", first["msg"]))
            # Name the changed key the message is about, else the config field.
            loc = ".".join(str(p) for p in first["loc"])
            field = next((k for k in changes if k in msg), None) or loc or None
            if field == "design" and isinstance(changes.get("design"), dict):
                field = next((f"design.{k}" for k in changes["design"] if k in msg), field)
            raise SimRigConfigError(f"{field}: {msg}", field) from exc


class SimRig(HardwareBackend):
    """A simulated rig. Seeded: same seed, same commands → same readings.

    Build it from a ``SimRigConfig`` (``config.build(rate_hz, clock)``) or with the keywords
    below (they make the config). ``config`` wins when given.
    """

    def __init__(
        self,
        params: FlexLinkParams | None = None,
        n_modes: int = 5,
        *,
        dt: float = 1e-3,
        clock: Clock = "realtime",
        actuator: ActuatorOptions | None = None,
        gauge_noise_v: float = 0.0,
        gauge_offset_v: float = 0.0,
        gauge_filter_hz: float | None = None,
        motor: MotorOptions | None = None,
        seed: int | None = 0,
        initial_angle: float = 0.0,
        initial_modal: npt.ArrayLike | None = None,
        config: SimRigConfig | None = None,
    ) -> None:
        super().__init__()
        if clock not in ("realtime", "virtual"):
            raise ValueError(f"clock must be 'realtime' or 'virtual', got {clock!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        if config is None:
            config = SimRigConfig.parse(
                {
                    "params": (params or FlexLinkParams.paper()).to_dict(),
                    "n_modes": n_modes,
                    "actuator": actuator or ActuatorOptions(),
                    "motor": motor,
                    "gauge_noise_v": gauge_noise_v,
                    "gauge_offset_v": gauge_offset_v,
                    "gauge_filter_hz": gauge_filter_hz,
                    "seed": seed,
                }
            )
        self.config = config
        self.params = config.flexlink_params
        #: what the loop designs its controllers on (``SimRigConfig.design``)
        self.design_params = config.design_params
        self.model = FlexLinkModel(self.params, config.n_modes)
        self.actuator = config.actuator
        self.motor = config.motor
        self.seed = config.seed
        self.clock = clock
        self._initial_angle = float(initial_angle)
        self._initial_modal = initial_modal
        self.encoder = Encoder(self.params.encoder_counts_per_rev)
        self._n = self.model.n_modes
        self._ns = self.model.n_states
        self._strain_C = self.model.output_matrix("strain")
        self._truth: FloatArray | None = None  # rows (t, applied torque, state), grown x2
        self._n_truth = 0
        self._set_period(float(dt))
        self._setup_state()

    # --- discretisation ------------------------------------------------------------------
    def _augmented(self) -> tuple[FloatArray, FloatArray]:
        """(A, B) of plant + anti-alias filter states (the filter acts on gauge volts/gain)."""
        A, B = self.model.A, self.model.B
        hz = self.config.gauge_filter_hz
        if hz is None:
            return A, B
        ng, ns = self._strain_C.shape[0], self._ns
        w = 2.0 * math.pi * hz
        Aa = np.zeros((ns + ng, ns + ng))
        Aa[:ns, :ns] = A
        Aa[ns:, :ns] = w * self._strain_C  # filtered strain f: ḟ = ω (S x − f)
        Aa[ns:, ns:] = -w * np.eye(ng)
        Ba = np.zeros((ns + ng, 1))
        Ba[:ns] = B
        return Aa, Ba

    def _set_period(self, dt: float) -> None:
        self.dt = dt
        A, B = self._augmented()
        n_whole = int(math.floor(self.actuator.delay_s / dt + 1e-9))
        frac = max(0.0, self.actuator.delay_s - n_whole * dt)
        if frac < 1e-12 * dt:
            frac = 0.0
        self._n_delay = n_whole
        self._delay_frac = frac
        self._Phi, gamma = discretize(A, B, dt)
        if frac == 0.0:
            self._gamma_old = np.zeros(A.shape[0])
            self._gamma_new = gamma[:, 0].copy()
        else:
            ga, gb = split_gammas(A, B, dt, frac)
            self._gamma_old, self._gamma_new = ga[:, 0].copy(), gb[:, 0].copy()
        self._full_gamma = gamma[:, 0].copy()
        if self.motor is not None:
            wc = 2.0 * math.pi * self.motor.current_bandwidth_hz
            self._i_decay = math.exp(-wc * dt)
            x = wc * dt
            # mean of the decaying part over a period (→ 1 as wc·dt → 0, where it underflows)
            self._i_mean = (1.0 - self._i_decay) / x if x > 1e-12 else 1.0

    def _setup_state(self) -> None:
        self.gauges = StrainGauges(
            self.params,
            offset_v=self.config.gauge_offset_v,
            noise_v=self.config.gauge_noise_v,
            seed=self.seed,
        )
        x = np.zeros(self._Phi.shape[0])
        x[0] = self._initial_angle
        if self._initial_modal is not None:
            given = np.atleast_1d(np.asarray(self._initial_modal, dtype=float))
            x[1 : 1 + min(given.size, self._n)] = given[: self._n]
        if x.size > self._ns:  # the filters start settled on the initial strains
            x[self._ns :] = self._strain_C @ x[: self._ns]
        self._x = x
        self._t = 0.0
        self._command = 0.0  # torque requested by write() [N m]
        self._applied = 0.0  # torque reaching the hub [N m], end of the last period
        self._tau_prev = 0.0  # hub torque at the end of the last period (before friction)
        self._current = 0.0  # [A] motor current
        held = 0.0
        # Commands u[k-n-1] .. u[k-1] in flight; each period appends u[k] and drops the oldest.
        self._line: collections.deque[float] = collections.deque([held] * (self._n_delay + 1))
        self._side = 1.0  # backlash contact side
        self._gap_time_left = 0.0  # [s] rotor still crossing the gap
        self._gap_time_total = 0.0  # [s] duration of the current crossing
        self._seq = 0
        self._enabled = False
        self._read_once = False
        self._rt_window: collections.deque[tuple[float, float]] = collections.deque()

    # --- lifecycle hooks -----------------------------------------------------------------
    def _do_configure(self) -> Capabilities:
        self._setup_state()
        p = self.params
        return Capabilities(
            name="sim",
            n_gauges=len(p.gauge_positions),
            gauge_positions_m=tuple(p.gauge_positions),
            encoder_counts_per_rev=p.encoder_counts_per_rev,
            torque_limit_nm=p.torque_limit,
            rates_hz=(1.0 / self.dt,),
            realtime=False,
            device="simulated",
            firmware=f"controlcore plant, {self._n} modes, {self.clock} clock",
            transport_delay_s=self.actuator.delay_s,
        )

    def _do_activate(self) -> None:
        self._enabled = True

    def _do_deactivate(self) -> None:
        self._command = 0.0
        self._enabled = False

    def _do_safe(self) -> None:
        self._command = 0.0
        self._enabled = False

    # --- time ----------------------------------------------------------------------------
    def now(self) -> float:
        if self.clock == "virtual":
            return self._t
        return time.monotonic()

    def advance(self, dt: float) -> None:
        """Virtual clock: move the plant by whole periods covering dt."""
        if self.clock != "virtual":
            return
        for _ in range(max(1, int(round(dt / self.dt)))):
            self._step_plant()

    @property
    def realtime_factor(self) -> float:
        """Plant time / wall time over the last second of reads (nan before two reads)."""
        w = self._rt_window
        if len(w) < 2 or w[-1][0] <= w[0][0]:
            return math.nan
        return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0])

    def retime(self, dt: float) -> None:
        """Change the step period [s], keeping the physical state (the emulator's rate switch)."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        x = self._x.copy()
        self._set_period(float(dt))
        self._x = x
        held = self._command if self._enabled else 0.0
        self._line = collections.deque([held] * (self._n_delay + 1))

    # --- physics -------------------------------------------------------------------------
    def _step_plant(self) -> None:
        a = self.actuator
        line = self._line
        line.append(self._command if self._enabled else 0.0)
        u_new = line[1]  # the command reaching the hub for the last dt - f of this period
        line.popleft()
        limit = self.params.torque_limit
        tau_new = saturate(u_new, limit)
        if self.motor is not None:
            tau_new = self._through_motor(tau_new)
        if a.backlash_rad > 0:
            tau_new = self._through_backlash(tau_new)
        tau_old = self._tau_prev  # what reached the hub until the delay's fraction elapsed
        self._tau_prev = tau_new
        friction = 0.0
        if a.coulomb_friction_nm > 0:
            rate = self._x[self._n + 1]
            friction = a.coulomb_friction_nm * math.tanh(rate / a.coulomb_velocity_rad_s)
        self._applied = tau_new - friction
        x = self._Phi @ self._x
        x += self._gamma_old * (tau_old - friction)
        x += self._gamma_new * (tau_new - friction)
        self._x = x
        self._t += self.dt

    def _through_motor(self, tau: float) -> float:
        """Torque over this period [N m] from a current loop chasing τ/K_t, voltage-limited."""
        m = self.motor
        assert m is not None
        lo, hi = m.current_limits(float(self._x[self._n + 1]))
        target = min(max(tau / m.torque_constant_nm_per_a, lo), hi)
        i0 = self._current
        self._current = target + (i0 - target) * self._i_decay
        return m.torque_constant_nm_per_a * (target + (i0 - target) * self._i_mean)

    def _through_backlash(self, tau: float) -> float:
        a = self.actuator
        if tau != 0.0:
            side = 1.0 if tau > 0 else -1.0
            if side != self._side:
                self._side = side
                self._gap_time_left = math.sqrt(2.0 * a.backlash_rad * a.rotor_inertia / abs(tau))
                self._gap_time_total = self._gap_time_left
        if self._gap_time_left > 0:
            self._gap_time_left -= self.dt
            return 0.0
        return tau

    def motor_angle(self) -> float:
        """The motor shaft angle [rad] (what the encoder sees)."""
        theta = float(self._x[0])
        b = self.actuator.backlash_rad
        if b <= 0:
            return theta
        if self._gap_time_left > 0 and self._gap_time_total > 0:
            # Crossing under constant torque: distance grows with the square of the time spent.
            frac = 1.0 - self._gap_time_left / self._gap_time_total
            return theta + self._side * b * (frac * frac - 0.5)
        # At contact the rotor sits at ±b/2 from the hub.
        return theta + self._side * b / 2.0

    # --- real-time path ------------------------------------------------------------------
    def _do_read(self) -> Reading:
        if self.clock == "realtime":
            # Lockstep: one period of plant time per cycle, never a catch-up with an old torque.
            if self._read_once:
                self._step_plant()
            self._read_once = True
        wall = time.monotonic()
        w = self._rt_window
        w.append((wall, self._t))
        while w[0][0] < wall - 1.0:
            w.popleft()
        counts = self.encoder.counts(self.motor_angle())
        x = self._x
        strains_true = x[self._ns :] if x.size > self._ns else self._strain_C @ x[: self._ns]
        volts = self.gauges.to_volts(strains_true)
        status = DeviceStatus.AMP_ENABLED if self._enabled else DeviceStatus.OK
        if self.gauges.clipped(volts):
            status |= DeviceStatus.ADC_CLIPPED
        self._seq += 1
        if self._truth is not None:
            self._log_truth(x)
        return Reading(
            t=self._t,
            hub_angle=self.encoder.angle(counts),
            strains=self.gauges.to_strain(volts),
            encoder_counts=counts,
            gauge_volts=volts,
            status=status,
            seq=self._seq,
        )

    def _do_write(self, torque_nm: float) -> None:
        if not self._enabled:
            raise BackendStateError("amplifier disabled")
        self._command = float(torque_nm)

    # --- ground truth for tests, experiments and the 3D view (never used by controllers) -
    def record_truth(self, on: bool = True, capacity: int = 4096) -> None:
        """Log (t, applied torque, true state) at every read from now on (or stop logging)."""
        self._truth = np.empty((max(1, capacity), self._ns + 2)) if on else None
        self._n_truth = 0

    def _log_truth(self, x: FloatArray) -> None:
        buf = self._truth
        assert buf is not None
        if self._n_truth == buf.shape[0]:
            buf = self._truth = np.concatenate([buf, np.empty_like(buf)])
        row = buf[self._n_truth]
        row[0], row[1] = self._t, self._applied
        row[2:] = x[: self._ns]
        self._n_truth += 1

    def truth_log(self) -> FloatArray:
        """(N, 2 + n_states): plant time [s], last applied torque [N m], state, per read."""
        if self._truth is None:
            return np.empty((0, self._ns + 2))
        return self._truth[: self._n_truth].copy()

    @property
    def true_state(self) -> FloatArray:
        return self._x[: self._ns].copy()

    @property
    def applied_torque(self) -> float:
        return self._applied
