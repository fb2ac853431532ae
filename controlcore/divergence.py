"""Slow divergence: growing motion at any frequency from 0.1 Hz up, against the reference.

The supervisor's other watchdogs look for a saturated limit cycle (≥ 15 Hz reversals) and for
chatter above 30 Hz of more than 1 N·m rms; a loop that is unstable by a hair grows for
seconds below both (a passivity PID with ki = 30 swings the hub at 0.9 Hz until the tip limit
stops it; joint PD at 2 ms grows at 90 Hz for 7 s). Two channels, each with its own measure of
"unmistakable":

- **Tracking error against the reference.** A stable loop's tracking error is bounded by what
  the reference puts in: its sensitivity peak (≤ 2 for any loop with sane margins) times the
  reference's peak-to-peak over the last ``reference_window_s`` (10 s: a whole period at
  0.1 Hz). A tracking error beyond ``reference_factor`` × that peak-to-peak plus
  ``error_floor_rad`` is growth the reference cannot explain, at any frequency: the hub swings
  further from the reference than the reference ever moved. It trips at the first swing past
  that bound, so the delay is at most half a period of the growing motion. The error the run
  starts with counts as reference motion (a run that does not home first).
- **High-frequency torque growth.** The applied torque through a 30 Hz high-pass (a
  divergence of a beam mode hardly moves the hub: at 90 Hz 1 N·m is 4e-5 rad, below one
  encoder count), its rms in 0.1 s blocks; a least-squares fit of log rms over the last 1 s
  of blocks with an e-folding rate above ``rate_per_s``, straight (R² ≥ 0.9: one loud block
  after quiet ones is a kick, not growth), and the latest block above ``torque_floor_nm``
  (ten times the default loops' noise torque) is exponential growth.
  Chatter that is big but steady stays the chatter detector's business.

Real-time safe: a few multiply-adds per cycle, a 10-point fit every 0.1 s.
"""

from __future__ import annotations

import collections
import math

__all__ = ["DivergenceDetector"]


class DivergenceDetector:
    """Fed every RUNNING cycle with the tracking error [rad], the applied torque [N m] and
    the reference [rad]; ``update`` returns a reason to fault, else ""."""

    BLOCK_S = 0.1  # [s] torque rms block
    FIT_BLOCKS = 10  # blocks in the growth fit (1 s)
    MIN_FIT_R2 = 0.9  # [-] how straight log rms must be to count as exponential growth

    def __init__(
        self,
        dt: float,
        *,
        error_floor_rad: float,
        reference_factor: float,
        reference_window_s: float,
        torque_floor_nm: float,
        rate_per_s: float,
        band_hz: float = 30.0,
    ) -> None:
        self.dt = float(dt)
        self.error_floor = float(error_floor_rad)
        self.reference_factor = float(reference_factor)
        self.torque_floor = float(torque_floor_nm)
        self.rate = float(rate_per_s)
        self.block_n = max(1, int(round(self.BLOCK_S / self.dt)))
        # reference min/max per block, over the reference window
        self.ref_blocks = max(1, int(math.ceil(reference_window_s / self.BLOCK_S)))
        # the same 2nd-order Butterworth high-pass as the chatter detector (bilinear, pre-warped)
        wc = math.tan(math.pi * min(band_hz, 0.45 / self.dt) * self.dt)
        k = 1.0 / (1.0 + math.sqrt(2.0) * wc + wc * wc)
        self._b = (k, -2.0 * k, k)
        self._a = (2.0 * (wc * wc - 1.0) * k, (1.0 - math.sqrt(2.0) * wc + wc * wc) * k)
        # the fit's abscissa: block centres 0..N-1 in seconds, centred
        n = self.FIT_BLOCKS
        xs = [(i - (n - 1) / 2.0) * self.BLOCK_S for i in range(n)]
        self._fit_x = xs
        self._fit_sxx = sum(x * x for x in xs)
        self.reset()

    def reset(self) -> None:
        self._k = 0
        self._env = 0.0  # |tracking error| [rad]
        self._ranges: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=self.ref_blocks
        )
        self._lo = math.inf
        self._hi = -math.inf
        self._start_error = 0.0
        self._x1 = self._x2 = self._y1 = self._y2 = 0.0
        self._sq = 0.0
        self._log_rms: collections.deque[float] = collections.deque(maxlen=self.FIT_BLOCKS)
        self._rms = 0.0

    def reference_span(self) -> float:
        """Peak-to-peak [rad] of the reference over the window (and the starting error)."""
        lo = min([self._lo, *(r[0] for r in self._ranges)])
        hi = max([self._hi, *(r[1] for r in self._ranges)])
        span = hi - lo if hi >= lo else 0.0
        if self._k <= self.ref_blocks * self.block_n:  # the run's first window
            span = max(span, self._start_error)
        return span

    def update(self, error: float, torque: float, reference: float) -> str:
        if self._k == 0:
            self._start_error = abs(error)
        self._k += 1
        # --- tracking error against the reference -----------------------------------------
        self._lo = min(self._lo, reference)
        self._hi = max(self._hi, reference)
        self._env = abs(error)
        # --- high-passed torque, rms per block --------------------------------------------
        b0, b1, b2 = self._b
        a1, a2 = self._a
        y = b0 * torque + b1 * self._x1 + b2 * self._x2 - a1 * self._y1 - a2 * self._y2
        self._x2, self._x1, self._y2, self._y1 = self._x1, torque, self._y1, y
        self._sq += y * y
        reason = ""
        if self._k % self.block_n == 0:
            self._ranges.append((self._lo, self._hi))
            self._lo, self._hi = math.inf, -math.inf
            self._rms = math.sqrt(self._sq / self.block_n)
            self._sq = 0.0
            self._log_rms.append(math.log(max(self._rms, 1e-12)))
            reason = self._torque_growth()
        if not reason:
            budget = self.error_floor + self.reference_factor * self.reference_span()
            if self._env > budget:
                reason = (
                    f"slow divergence: tracking error {self._env:.3f} rad, beyond "
                    f"{budget:.3f} rad ({self.reference_factor:g} x the reference's "
                    f"{self.reference_span():.3f} rad peak-to-peak + {self.error_floor:g} rad)"
                )
        return reason

    def _torque_growth(self) -> str:
        if len(self._log_rms) < self.FIT_BLOCKS or self._rms < self.torque_floor:
            return ""
        ys = list(self._log_rms)
        mean = sum(ys) / len(ys)
        slope = sum(x * (y - mean) for x, y in zip(self._fit_x, ys, strict=True)) / self._fit_sxx
        if slope < self.rate:
            return ""
        # Exponential growth is a straight line in log rms; one loud block after quiet ones
        # (a step's kick, a square wave's edge) fits it badly.
        ss_tot = sum((y - mean) ** 2 for y in ys)
        ss_res = sum((y - mean - slope * x) ** 2 for x, y in zip(self._fit_x, ys, strict=True))
        if ss_tot <= 0 or ss_res > (1.0 - self.MIN_FIT_R2) * ss_tot:
            return ""
        return (
            f"slow divergence: torque above 30 Hz growing e-fold in {1.0 / slope:.2f} s, "
            f"now {self._rms:.2f} N·m rms"
        )
