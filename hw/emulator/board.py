"""The emulated DAQ board: the protocol core of ``hw.device`` with a simulated rig behind it.

``EmulatedBoard`` is what the board's MCU and its analogue front end do, with no I/O and no
clock of its own: ``receive(data, t_us)`` runs host bytes through ``DeviceCore``, ``tick()``
advances the device clock one period, steps the plant with the time-weighted average of the
torque the board applied during that period, samples the encoder and the gauges (16-bit codes)
and returns the SAMPLE frame. Time is the device clock in µs (not wrapped here; the core gets
it wrapped to 32 bits).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controlcore.params import FlexLinkParams
from controlcore.signals import DeviceStatus

from ..device import DeviceConfig, DeviceCore, InputFlag
from ..protocol import CapsFlag
from ..sim import ActuatorOptions, SimRig

__all__ = ["EMULATOR_RATES_HZ", "EmulatedBoard"]

#: Rates the emulated board accepts in HELLO [Hz] (each divides 1 MHz).
EMULATOR_RATES_HZ = (250, 500, 1000, 2000, 4000, 5000, 8000, 10000)


class EmulatedBoard:
    """``DeviceCore`` + ``SimRig``; ``clock_us`` gives the device time at which an output
    change is stamped (the realtime clock reads the wall clock between ticks)."""

    def __init__(
        self,
        clock_us: Callable[[], int],
        *,
        rate_hz: int = 1000,
        params: FlexLinkParams | None = None,
        n_modes: int = 5,
        actuator: ActuatorOptions | None = None,
        gauge_noise_v: float = 0.0,
        seed: int | None = 0,
        device_id: int = 0x454D55,
    ) -> None:
        if rate_hz not in EMULATOR_RATES_HZ:
            raise ValueError(f"rate_hz must be one of {EMULATOR_RATES_HZ}, got {rate_hz}")
        self._clock_us = clock_us
        self.rig = SimRig(
            params,
            n_modes,
            dt=1.0 / rate_hz,
            clock="virtual",
            actuator=actuator,
            gauge_noise_v=gauge_noise_v,
            seed=seed,
        )
        p = self.rig.params
        # 16-bit codes: the rig's ADC LSB when it has <= 16 bits, else a coarser 16-bit scale.
        self.volts_per_code = (
            self.rig.gauges.lsb if p.adc_bits <= 16 else 2.0 * p.adc_range / 65536.0
        )
        self.config = DeviceConfig(
            gauge_positions_m=tuple(p.gauge_positions),
            gauge_volts_per_strain=(p.strain_to_volts,) * len(p.gauge_positions),
            gauge_volts_per_code=self.volts_per_code,
            encoder_counts_per_rev=p.encoder_counts_per_rev,
            torque_limit_nm=p.torque_limit,
            rates_hz=EMULATOR_RATES_HZ,
            default_rate_hz=rate_hz,
            device_id=device_id,
            name="flexlink-emulator v1",
            flags=int(CapsFlag.EMULATED),
        )
        self.core = DeviceCore(self.config)
        self.estop = False
        self.last_output_change_us = 0
        self.reset_clock()
        self._restart_rig()

    def reset_clock(self) -> None:
        self.now_us = 0  # device time of the last tick [µs] (not wrapped)
        self.period_us = self.core.period_us
        self._seg_start_us = 0  # start of the current torque-integration segment
        self._tau_integral = 0.0  # [N m µs] over the current period
        self.ticks = 0

    def _restart_rig(self) -> None:
        self.rig.close()
        self.rig.configure()
        self.rig.activate()

    def reset(self) -> None:
        """Reboot the board and put the arm back at rest."""
        self.estop = False
        self.core.power_up()
        self._restart_rig()
        if self.rig.dt != 1.0 / self.core.rate_hz:
            self.rig.retime(1.0 / self.core.rate_hz)
        self.period_us = self.core.period_us
        self.note_output()

    def note_output(self, before: float | None = None) -> None:
        if before is None or self.core.output_torque_nm != before:
            self.last_output_change_us = self._clock_us()

    def _integrate_to(self, t_us: int) -> None:
        if t_us > self._seg_start_us:
            self._tau_integral += self.core.output_torque_nm * (t_us - self._seg_start_us)
            self._seg_start_us = t_us

    def receive(self, data: bytes, t_us: int) -> bytes:
        """Host bytes received at device time ``t_us``; returns the reply frames."""
        self._integrate_to(t_us)
        before_tau, before_rate = self.core.output_torque_nm, self.core.rate_hz
        out = self.core.receive(data, t_us)
        self.note_output(before_tau)
        if self.core.rate_hz != before_rate:
            self.rig.retime(1.0 / self.core.rate_hz)
            self.period_us = self.core.period_us
        return out

    def tick(self) -> bytes:
        """Advance one period: plant step with the period's mean torque, sample, watchdog;
        returns what the core transmits (the SAMPLE while streaming)."""
        period_us = self.period_us
        t_us = self.now_us + period_us
        self._integrate_to(t_us)
        avg = self._tau_integral / period_us
        self._tau_integral = 0.0
        rig = self.rig
        rig.write(avg)
        rig.advance(rig.dt)
        self.now_us = t_us
        self.ticks += 1
        reading = rig.read()
        codes = np.clip(np.rint(reading.gauge_volts / self.volts_per_code), -32768, 32767)
        inputs = InputFlag.NONE
        if reading.status & DeviceStatus.ADC_CLIPPED:
            inputs |= InputFlag.ADC_CLIPPED
        if self.estop:
            inputs |= InputFlag.ESTOP
        before = self.core.output_torque_nm
        out = self.core.tick(
            t_us & 0xFFFFFFFF, reading.encoder_counts, [int(c) for c in codes], inputs
        )
        self.note_output(before)
        return out
