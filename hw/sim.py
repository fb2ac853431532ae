"""The simulated rig: the controlcore plant behind the same contract as a physical rig.

Inside: an exact-ZOH ``Plant`` of the coupled model, an encoder and strain-gauge chain
(``controlcore.sensors``), and an actuator model — a torque-mode amplifier with saturation,
optional transport delay, Coulomb friction on the hub and gear backlash between the motor shaft
(where the encoder sits) and the hub.

Backlash model (width b [rad]): the motor shaft sits at θ_motor = θ_hub + s·b/2 where s = ±1
is the contact side, which follows the sign of the applied torque. After a sign change the rotor
crosses the gap (time √(2·b·J_m/|τ|) for a rotor inertia J_m), during which no torque reaches
the hub. So the encoder reads a position off by ±b/2 and the hub sees torque gaps at reversals:
the paper's explanation of its 0.015 rad tracking error.

Clocks: ``clock="realtime"`` follows ``time.monotonic()`` (each read advances the plant to the
wall clock in whole periods); ``clock="virtual"`` advances one period per ``advance(dt)``, so an
offline run is exactly reproducible and as fast as the machine allows.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.plant import Plant
from controlcore.sensors import Encoder, StrainGauges, saturate
from controlcore.signals import DeviceStatus, Reading

from .base import BackendStateError, Capabilities, HardwareBackend

__all__ = ["SimRig", "ActuatorOptions"]


@dataclass(frozen=True)
class ActuatorOptions:
    """Non-idealities of the simulated drive train (all off by default)."""

    backlash_rad: float = 0.0  # [rad] gear play between motor shaft and hub
    rotor_inertia: float = 1e-5  # [kg m^2] motor rotor, sets the gap-crossing time
    coulomb_friction_nm: float = 0.0  # [N m] hub dry friction
    coulomb_velocity_rad_s: float = 1e-3  # [rad/s] smoothing band of the friction sign
    delay_s: float = 0.0  # [s] transport delay of the torque command

    def __post_init__(self) -> None:
        for name in ("backlash_rad", "rotor_inertia", "coulomb_friction_nm", "delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if not self.coulomb_velocity_rad_s > 0:
            raise ValueError("coulomb_velocity_rad_s must be > 0")
        if self.backlash_rad > 0.5:
            raise ValueError("backlash_rad must be <= 0.5 rad")
        if self.delay_s > 0.1:
            raise ValueError("delay_s must be <= 0.1 s")


class SimRig(HardwareBackend):
    """A simulated rig. Seeded: same seed, same commands → same readings."""

    def __init__(
        self,
        params: FlexLinkParams | None = None,
        n_modes: int = 5,
        *,
        dt: float = 1e-3,
        clock: Literal["realtime", "virtual"] = "realtime",
        actuator: ActuatorOptions | None = None,
        gauge_noise_v: float = 0.0,
        gauge_offset_v: float = 0.0,
        seed: int | None = 0,
        initial_angle: float = 0.0,
        initial_modal: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        if clock not in ("realtime", "virtual"):
            raise ValueError(f"clock must be 'realtime' or 'virtual', got {clock!r}")
        self.params = params or FlexLinkParams.paper()
        self.model = FlexLinkModel(self.params, n_modes)
        self.dt = float(dt)
        self.clock = clock
        self.actuator = actuator or ActuatorOptions()
        self.seed = seed
        self._gauge_noise_v = gauge_noise_v
        self._gauge_offset_v = gauge_offset_v
        self._initial_angle = initial_angle
        self._initial_modal = initial_modal
        self.plant = Plant(self.model, self.dt)
        self.encoder = Encoder(self.params.encoder_counts_per_rev)
        self._strain_C = self.model.output_matrix("strain")
        self._n = self.model.n_modes
        self._setup_state()

    def _setup_state(self) -> None:
        self.gauges = StrainGauges(
            self.params,
            offset_v=self._gauge_offset_v,
            noise_v=self._gauge_noise_v,
            seed=self.seed,
        )
        modal = None
        if self._initial_modal is not None:
            modal = np.zeros(self._n)
            given = np.asarray(self._initial_modal, dtype=float)
            modal[: given.size] = given[: self._n]
        self.plant.reset(self._initial_angle, modal)
        self._t = 0.0
        self._t0_wall: float | None = None
        self._command = 0.0  # torque requested by write() [N m]
        self._applied = 0.0  # torque reaching the hub [N m]
        n_delay = int(round(self.actuator.delay_s / self.dt))
        self._delay_line: collections.deque[float] = collections.deque([0.0] * n_delay)
        self._side = 1.0  # backlash contact side
        self._gap_time_left = 0.0  # [s] rotor still crossing the gap
        self._gap_time_total = 0.0  # [s] duration of the current crossing
        self._seq = 0
        self._enabled = False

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

    def _catch_up(self) -> None:
        """Real-time clock: advance the plant to the wall clock (at most 0.1 s at once)."""
        wall = time.monotonic()
        if self._t0_wall is None:
            self._t0_wall = wall - self._t
        target = wall - self._t0_wall
        steps = int((target - self._t) / self.dt + 1e-9)
        if steps > 100:
            # A long stall (debugger, suspended process): do not replay it, jump the clock.
            self._t0_wall = wall - self._t - 100 * self.dt
            steps = 100
        for _ in range(steps):
            self._step_plant()

    def retime(self, dt: float) -> None:
        """Change the step period [s], keeping the physical state (the emulator's rate switch)."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        state = self.plant.state.copy()
        self.dt = float(dt)
        self.plant = Plant(self.model, self.dt)
        self.plant.state = state
        n_delay = int(round(self.actuator.delay_s / self.dt))
        held = self._command if self._enabled else 0.0
        self._delay_line = collections.deque([held] * n_delay)

    # --- physics -------------------------------------------------------------------------
    def _step_plant(self) -> None:
        a = self.actuator
        cmd = self._command if self._enabled else 0.0
        if self._delay_line:
            self._delay_line.append(cmd)
            cmd = self._delay_line.popleft()
        tau = saturate(cmd, self.params.torque_limit)
        if a.backlash_rad > 0:
            tau = self._through_backlash(tau)
        if a.coulomb_friction_nm > 0:
            rate = self.plant.state[self._n + 1]
            tau -= a.coulomb_friction_nm * math.tanh(rate / a.coulomb_velocity_rad_s)
        self._applied = tau
        self.plant.step(tau)
        self._t += self.dt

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
        theta = float(self.plant.state[0])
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
            self._catch_up()
        counts = self.encoder.counts(self.motor_angle())
        strains_true = self._strain_C @ self.plant.state
        volts = self.gauges.to_volts(strains_true)
        status = DeviceStatus.AMP_ENABLED if self._enabled else DeviceStatus.OK
        if self.gauges.clipped(volts):
            status |= DeviceStatus.ADC_CLIPPED
        self._seq += 1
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

    # --- ground truth for tests and the 3D view (never used by controllers) -------------
    @property
    def true_state(self) -> np.ndarray:
        return self.plant.state.copy()

    @property
    def applied_torque(self) -> float:
        return self._applied
