"""Sensor and actuator models of the rig, seeded for reproducibility.

- ``Encoder``: an incremental encoder, θ → integer counts → quantised θ.
- ``StrainGauges``: quarter bridges + instrumentation amplifiers + ADC. The forward path is
  strain → volts (gauge factor × strain × excitation / 4 × amplifier gain, plus offset and
  Gaussian noise, clipped to the ADC range and quantised); ``to_strain`` is the calibration
  a real rig applies to the volts it reads.
- ``saturate``: the amplifier's torque limit.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from .params import FlexLinkParams

__all__ = ["Encoder", "StrainGauges", "saturate"]

FloatArray = npt.NDArray[np.float64]


def saturate(torque: float, limit: float) -> float:
    """Clamp a torque [N m] to ±limit; a non-finite torque becomes 0 (the safe command)."""
    if not math.isfinite(torque):
        return 0.0
    return max(-limit, min(limit, torque))


class Encoder:
    """Incremental encoder with ``counts_per_rev`` counts after quadrature decoding."""

    def __init__(self, counts_per_rev: int) -> None:
        if counts_per_rev < 4:
            raise ValueError(f"counts_per_rev must be >= 4, got {counts_per_rev}")
        self.counts_per_rev = int(counts_per_rev)
        self.resolution = 2.0 * math.pi / self.counts_per_rev  # [rad/count]

    def counts(self, angle: float) -> int:
        """Counts for a true angle [rad] (floor, as a counter does between edges)."""
        return math.floor(angle / self.resolution + 1e-9)

    def angle(self, counts: int) -> float:
        """Angle [rad] of a count value."""
        return counts * self.resolution


class StrainGauges:
    """Bridge + amplifier + ADC for each gauge, with per-channel offset and noise.

    Parameters come from ``FlexLinkParams`` (gauge factor, excitation, gain, ADC range/bits);
    ``offset_v`` [V] and ``noise_v`` [V rms] are per-channel scalars or arrays.
    """

    def __init__(
        self,
        params: FlexLinkParams,
        *,
        offset_v: npt.ArrayLike = 0.0,
        noise_v: npt.ArrayLike = 0.0,
        seed: int | None = 0,
    ) -> None:
        n = len(params.gauge_positions)
        self.n = n
        self.volts_per_strain = params.strain_to_volts  # [V per unit strain]
        self.adc_range = params.adc_range  # [V], ±
        self.lsb = 2.0 * params.adc_range / (2**params.adc_bits)  # [V/LSB]
        self.offset_v = np.broadcast_to(np.asarray(offset_v, dtype=float), (n,)).copy()
        self.noise_v = np.broadcast_to(np.asarray(noise_v, dtype=float), (n,)).copy()
        if not (np.all(np.isfinite(self.offset_v)) and np.all(np.isfinite(self.noise_v))):
            raise ValueError("offset_v and noise_v must be finite")
        if np.any(self.noise_v < 0):
            raise ValueError("noise_v must be >= 0")
        self._rng = np.random.default_rng(seed)
        self._noisy = bool(np.any(self.noise_v > 0))

    def reseed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def to_volts(self, strains: FloatArray) -> FloatArray:
        """Strains [-] → ADC volts [V] (offset, noise, clipping, quantisation)."""
        v = strains * self.volts_per_strain + self.offset_v
        if self._noisy:
            v = v + self._rng.standard_normal(self.n) * self.noise_v
        v = np.clip(v, -self.adc_range, self.adc_range - self.lsb)
        return np.round(v / self.lsb) * self.lsb

    def clipped(self, volts: FloatArray) -> bool:
        """True when any channel sits on an ADC rail."""
        return volts.min() <= -self.adc_range or volts.max() >= self.adc_range - self.lsb

    def to_strain(self, volts: FloatArray, offset_v: npt.ArrayLike | None = None) -> FloatArray:
        """The calibration: volts [V] → strain [-], removing a known (tared) offset."""
        off = self.offset_v if offset_v is None else np.asarray(offset_v, dtype=float)
        return (np.asarray(volts, dtype=float) - off) / self.volts_per_strain
