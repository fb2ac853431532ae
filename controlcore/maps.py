"""Gain maps: two gains of a controller swept over a grid, stability and performance per point.

``gain_map(spec, x=("kp", 0.5, 6, 64), y=("kv", 0.1, 3, 64))`` returns a ``GainMap`` with, at
each grid point (arrays indexed [iy, ix]):

- the linear stability of the sampled loop as ``controlcore.margins`` defines it: the
  spectral radius of the closed loop (truth plant with the rig's delay, the law's estimator
  and law linearised, no saturation or quantisation) and the delay margin [s] (the largest
  total transport delay with the loop still stable, the controller's own delay compensation
  unchanged), batched: one stacked eigenvalue call per delay tried;
- the time-domain metrics of the spec's reference from ``controlcore.batch.run_batch`` with
  the supervisor's checks: settling time (2 % band) and overshoot of the true tip angle,
  rise time, peak true tip deflection, torque rms, saturated fraction of the samples, and the
  end mode (IDLE, or FAULT with the supervisor's reason). The definitions are
  ``controlcore.analysis.step_metrics``'s.

The delay margin's bisection stops at dt/2^``delay_iterations`` (dt/64 by default, 16 µs at
1 kHz); ``margins()`` bisects on to dt/65536 from the same bracket, so the map's value is at
most dt/64 below it (``tests/controlcore/test_maps.py`` checks both, point by point).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from threadpoolctl import threadpool_limits

from .batch import (  # the batch engine's loop assembly
    FAULT,
    LoopParts,
    _assemble,
    _groups,
    _setup,
    run_batch,
)
from .experiment import ExperimentSpec
from .margins import MAX_DELAY_S

__all__ = ["Axis", "GainMap", "gain_map", "MAP_METRICS", "MAX_POINTS_PER_AXIS"]

FloatArray = npt.NDArray[np.float64]

#: Largest grid side a map accepts.
MAX_POINTS_PER_AXIS = 128
#: Every metric of a map: name → (unit, description).
MAP_METRICS: dict[str, tuple[str, str]] = {
    "spectral_radius": ("", "max |eigenvalue| of the sampled closed loop (< 1: stable)"),
    "delay_margin_s": ("s", "largest transport delay with the linear loop stable"),
    "settling_time_s": ("s", "2 % settling of the true tip angle (inf: never)"),
    "overshoot_pct": ("%", "overshoot of the true tip angle"),
    "rise_time_s": ("s", "10-90 % rise of the true tip angle"),
    "peak_tip_deflection_m": ("m", "peak |true tip deflection|"),
    "peak_torque_nm": ("N m", "peak |torque| applied"),
    "torque_rms_nm": ("N m", "rms of the applied torque"),
    "saturation_fraction": ("", "fraction of samples with the request at the torque limit"),
    "fault_time_s": ("s", "time of the supervisor's FAULT (nan: the run completed)"),
}


@dataclass(frozen=True)
class Axis:
    """One swept gain: ``name`` from ``lo`` to ``hi`` in ``n`` points, log-spaced if ``log``."""

    name: str
    lo: float
    hi: float
    n: int
    log: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.n, int) and 2 <= self.n <= MAX_POINTS_PER_AXIS):
            raise ValueError(f"{self.name}: n must be an integer in [2, {MAX_POINTS_PER_AXIS}]")
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo < self.hi):
            raise ValueError(f"{self.name}: need finite lo < hi, got {self.lo}, {self.hi}")
        if self.log and self.lo <= 0:
            raise ValueError(f"{self.name}: a log axis needs lo > 0, got {self.lo}")

    @property
    def values(self) -> FloatArray:
        if self.log:
            return np.geomspace(self.lo, self.hi, self.n)
        return np.linspace(self.lo, self.hi, self.n)


@dataclass
class GainMap:
    """A computed map. ``metrics[name]`` is (ny, nx); ``mode``/``reason`` are ny lists of nx."""

    x: Axis
    y: Axis
    xs: FloatArray
    ys: FloatArray
    metrics: dict[str, FloatArray]
    stable: npt.NDArray[np.bool_]
    mode: list[list[str]]
    reason: list[list[str]]
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (inf and nan as None)."""

        def clean(a: FloatArray) -> list:
            return [[float(v) if math.isfinite(v) else None for v in row] for row in a]

        return {
            "x": {"name": self.x.name, "values": self.xs.tolist(), "log": self.x.log},
            "y": {"name": self.y.name, "values": self.ys.tolist(), "log": self.y.log},
            "metrics": {k: clean(v) for k, v in self.metrics.items()},
            "units": {k: MAP_METRICS[k][0] for k in self.metrics},
            "stable": self.stable.tolist(),
            "mode": self.mode,
            "reason": self.reason,
            "meta": self.meta,
        }

    def to_csv(self) -> str:
        """One row per point: the two gains, every metric, stable, mode, reason."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        names = list(self.metrics)
        units = [MAP_METRICS[n][0] for n in names]
        w.writerow([self.x.name, self.y.name]
                   + [f"{n} [{u}]" if u else n for n, u in zip(names, units, strict=True)]
                   + ["stable", "mode", "reason"])  # fmt: skip
        for iy, yv in enumerate(self.ys):
            for ix, xv in enumerate(self.xs):
                w.writerow([repr(float(xv)), repr(float(yv))]
                           + [repr(float(self.metrics[n][iy, ix])) for n in names]
                           + [int(self.stable[iy, ix]), self.mode[iy][ix],
                              self.reason[iy][ix]])  # fmt: skip
        return buf.getvalue()

    def to_npz(self) -> bytes:
        """numpy .npz: x, y, stable, fault (bool), every metric (ny, nx) and reasons."""
        buf = io.BytesIO()
        fault = np.array([[m == "FAULT" for m in row] for row in self.mode])
        np.savez_compressed(
            buf, x=self.xs, y=self.ys, x_name=self.x.name, y_name=self.y.name,
            stable=self.stable, fault=fault, reason=np.array(self.reason, dtype=str),
            **self.metrics,
        )  # fmt: skip
        return buf.getvalue()


def _axis(a: Axis | Sequence[Any], log: bool) -> Axis:
    if isinstance(a, Axis):
        return a
    if len(a) != 4:
        raise ValueError("an axis is (name, lo, hi, n)")
    name, lo, hi, n = a
    return Axis(str(name), float(lo), float(hi), int(n), bool(log))


def gain_map(
    spec: ExperimentSpec | dict[str, Any],
    x: Axis | Sequence[Any] = ("kp", 0.5, 6.0, 32),
    y: Axis | Sequence[Any] = ("kv", 0.1, 3.0, 32),
    *,
    log: bool | tuple[bool, bool] = False,
    progress: Callable[[float], None] | None = None,
    delay_margin: bool = True,
    delay_iterations: int = 6,
    cancelled: Callable[[], bool] | None = None,
) -> GainMap:
    """The map of ``spec``'s controller over gains ``x`` × ``y`` (see the module docstring).

    ``log``: log-spaced axes (one flag for both or one per axis). ``progress(fraction)`` is
    called as the work goes (linear analysis 0–0.3, time domain 0.3–1). ``cancelled()``,
    polled between stages, aborts with ``MapCancelled``. Raises ``ValueError`` for a bad axis
    (the message names it), ``pydantic.ValidationError`` for a gain out of its bounds and
    ``controlcore.batch.BatchUnsupported`` for a law the batch engine does not model.
    """
    s = spec if isinstance(spec, ExperimentSpec) else ExperimentSpec.model_validate(spec)
    lx, ly = (log, log) if isinstance(log, bool) else log
    ax, ay = _axis(x, lx), _axis(y, ly)
    if ax.name == ay.name:
        raise ValueError(f"x and y sweep the same gain {ax.name!r}")
    fields = s.controller.controller_class.Gains.model_fields
    for a in (ax, ay):
        if a.name not in fields or fields[a.name].annotation not in (float, int):
            numeric = sorted(k for k, f in fields.items() if f.annotation in (float, int))
            raise ValueError(f"{a.name!r} is not a numeric gain of {s.controller.name}; "
                             f"choose from {numeric}")  # fmt: skip
    xs, ys = ax.values, ay.values
    gx, gy = np.meshgrid(xs, ys)  # [iy, ix]
    points = [{ax.name: float(a), ay.name: float(b)} for a, b in
              zip(gx.ravel(), gy.ravel(), strict=True)]  # fmt: skip
    # validate every point's gains before any work: a bound violated names the gain
    cls = s.controller.controller_class
    base = dict(s.controller.gains)
    cls.Gains.model_validate({**base, **points[0]})
    cls.Gains.model_validate({**base, **points[-1]})

    def report(f: float) -> None:
        if progress is not None:
            progress(min(1.0, max(0.0, f)))
        if cancelled is not None and cancelled():
            raise MapCancelled("map cancelled")

    report(0.0)
    rho, margin = linear_analysis(s, points, delay_margin, delay_iterations,
                                  lambda f: report(0.3 * f))  # fmt: skip
    report(0.3)
    batch = run_batch(s, points, supervise=True, progress=lambda f: report(0.3 + 0.7 * f))
    shape = (ay.n, ax.n)
    metrics = {"spectral_radius": rho.reshape(shape), "delay_margin_s": margin.reshape(shape)}
    for name in MAP_METRICS:
        if name in batch.metrics:
            metrics[name] = batch.metrics[name].reshape(shape)
    metrics["fault_time_s"] = batch.fault_time_s.reshape(shape)
    mode = ["FAULT" if m == FAULT else "IDLE" for m in batch.mode]
    report(1.0)
    return GainMap(
        x=ax, y=ay, xs=xs, ys=ys, metrics=metrics, stable=(rho < 1.0).reshape(shape),
        mode=[mode[i * ax.n:(i + 1) * ax.n] for i in range(ay.n)],
        reason=[batch.reason[i * ax.n:(i + 1) * ax.n] for i in range(ay.n)],
        meta={"controller": s.controller.model_dump(mode="json"),
              "reference": s.reference.model_dump(mode="json"),
              "duration_s": s.duration_s, "rate_hz": s.rate_hz,
              "delay_s": batch.meta["delay_s"], "angle": batch.meta["angle"],
              "delay_margin_resolution_s": batch.meta["dt"] / 2**delay_iterations},
    )  # fmt: skip


class MapCancelled(RuntimeError):
    """``gain_map`` was cancelled (its ``cancelled()`` returned True)."""


# --- linear analysis, batched -------------------------------------------------------------
def _closed(parts: LoopParts, sel: npt.NDArray[np.int64]) -> FloatArray:
    """Closed-loop matrices (len(sel), n, n) of the linear loop: θ unquantised, no saturation.

    X⁺ = F X + f_θ θ + f_τ τ with θ = X₀ and τ = W X + w_θ θ (+ the LQR's −kz·I, with
    I⁺ = I + dt·(θ̂ − θ_d) inside its zone)."""
    F, w = parts.F, parts.F.shape[0]
    Wf = parts.W[sel].copy()
    Wf[:, 0] += parts.w_theta[sel]
    base = F.copy()
    base[:, 0] += parts.f_theta
    rows = parts.rows
    k_int = rows.k_int[sel] if rows.k_int is not None else None
    has_int = k_int is not None and bool(np.any(k_int != 0))
    n = w + (1 if has_int else 0)
    A = np.zeros((sel.size, n, n))
    A[:, :w, :w] = base[None] + parts.f_tau[None, :, None] * Wf[:, None, :]
    if has_int:
        assert parts.theta_hat is not None and k_int is not None
        th = parts.theta_hat.copy()
        th[0] += parts.theta_hat_theta
        on = (k_int != 0).astype(float)
        A[:, w, :w] = parts.dt_int * th[None, :] * on[:, None]
        A[:, w, w] = on
        A[:, :w, w] = -parts.f_tau[None, :] * k_int[:, None]
    return A


def _rho(A: FloatArray) -> FloatArray:
    return np.max(np.abs(np.linalg.eigvals(A)), axis=1)


def linear_analysis(
    spec: ExperimentSpec,
    points: Sequence[dict[str, Any]],
    delay_margin: bool = True,
    iterations: int = 6,
    progress: Callable[[float], None] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """(spectral radius, delay margin [s]) per point, as ``margins()`` computes them.

    The delay margin scans the plant's delay upward from the rig's in steps of dt (as
    ``margins`` does) and bisects the first unstable step ``iterations`` times; inf when the
    loop is still stable at ``margins.MAX_DELAY_S``; 0 when it is unstable at the rig's delay.
    """
    su = _setup(spec)
    dt, d0 = su.dt, su.delay_s
    groups, _ = _groups(su, spec, points, d0)
    n = len(points)
    rho = np.full(n, np.nan)
    margin = np.zeros(n)
    with threadpool_limits(limits=1, user_api="blas"):
        for idx, parts in groups:
            all_sel = np.arange(idx.size)
            rho[idx] = _rho(_closed(parts, all_sel))
            if not delay_margin:
                continue
            stable = rho[idx] < 1.0
            margin[idx] = _delay_margin(su, parts, idx, stable, dt, d0, iterations, progress)
    if not delay_margin:
        margin[:] = np.nan
    return rho, margin


def _delay_margin(su: Any, parts: LoopParts, idx: npt.NDArray[np.int64],
                  stable: npt.NDArray[np.bool_], dt: float, d0: float, iterations: int,
                  progress: Callable[[float], None] | None) -> FloatArray:  # fmt: skip
    """margins()'s scan and bisection over the points of one group (``stable`` at d0)."""
    cache: dict[float, LoopParts] = {}

    def at(d: float) -> LoopParts:
        key = round(d, 15)
        if key not in cache:
            assert parts.front is not None
            p = _assemble(su.truth, parts.front, parts.rows, dt, d, su.est)
            cache[key] = p
        return cache[key]

    m = idx.size
    out = np.zeros(m)
    scan = np.arange(d0 + dt, MAX_DELAY_S + 1e-12, dt)
    running = np.nonzero(stable)[0]
    prev = np.full(m, d0)
    hi = np.full(m, np.nan)
    for j, d in enumerate(scan):
        if running.size == 0:
            break
        ok = _rho(_closed(at(float(d)), running)) < 1.0
        bad = running[~ok]
        hi[bad] = d
        prev[running[ok]] = d
        running = running[ok]
        if progress is not None:
            progress(0.8 * (j + 1) / scan.size)
    out[running] = math.inf  # stable over the whole scan: margins() reports inf
    if scan.size and running.size:
        # margins() reports the last scan point when it is stable there (MAX_DELAY_S − ε)
        last = float(scan[-1])
        if last < MAX_DELAY_S - 1e-12:
            out[running] = last
    # bisection of [prev, hi] for those that went unstable, on a dyadic grid of the step
    todo = np.nonzero(stable & np.isfinite(hi))[0]
    lo, up = prev[todo].copy(), hi[todo].copy()
    for it in range(iterations):
        mid = 0.5 * (lo + up)
        ok = np.zeros(todo.size, dtype=bool)
        for d in np.unique(mid):
            sel = np.nonzero(mid == d)[0]
            ok[sel] = _rho(_closed(at(float(d)), todo[sel])) < 1.0
        lo = np.where(ok, mid, lo)
        up = np.where(ok, up, mid)
        if progress is not None:
            progress(0.8 + 0.2 * (it + 1) / iterations)
    out[todo] = lo
    unstable = np.nonzero(~stable)[0]
    if unstable.size:
        out[unstable] = _nearest_interval(at, unstable, dt, d0, iterations)
    return out


def _nearest_interval(at: Callable[[float], LoopParts], sel: npt.NDArray[np.int64],
                      dt: float, d0: float, iterations: int) -> FloatArray:  # fmt: skip
    """margins() for a loop unstable at the rig's delay: the upper edge of the stable delay
    interval nearest d0, from a scan of 0…MAX_DELAY_S in steps of dt/2 (0 if none)."""
    grid = np.arange(0.0, MAX_DELAY_S + 1e-12, 0.5 * dt)
    ok = np.zeros((sel.size, grid.size), dtype=bool)
    for j, d in enumerate(grid):
        ok[:, j] = _rho(_closed(at(float(d)), sel)) < 1.0

    def bisect(rows: npt.NDArray[np.int64], lo: FloatArray, hi: FloatArray,
               up: bool) -> FloatArray:  # fmt: skip
        """Edge between grid neighbours: stable lo/unstable hi (up=False), or the reverse."""
        lo, hi = lo.copy(), hi.copy()
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            good = np.zeros(rows.size, dtype=bool)
            for d in np.unique(mid):
                k = np.nonzero(mid == d)[0]
                good[k] = _rho(_closed(at(float(d)), sel[rows[k]])) < 1.0
            if up:  # unstable lo, stable hi: the first stable value
                hi, lo = np.where(good, mid, hi), np.where(good, lo, mid)
            else:
                lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
        return hi if up else lo

    out = np.zeros(sel.size)
    # intervals per point on the grid: (first index, last index) of each stable run
    best = np.full(sel.size, np.inf)
    pick = np.full((sel.size, 2), -1, dtype=np.int64)
    for i in range(sel.size):
        runs, start = [], None
        for j, good in enumerate(ok[i]):
            if good and start is None:
                start = j
            if not good and start is not None:
                runs.append((start, j - 1))
                start = None
        if start is not None:
            runs.append((start, grid.size - 1))
        for a, b in runs:  # distance on the grid edges, refined below for the winner
            dist = 0.0 if grid[a] <= d0 <= grid[b] else min(abs(grid[a] - d0), abs(grid[b] - d0))
            if dist < best[i]:
                best[i], pick[i] = dist, (a, b)
    has = np.nonzero(pick[:, 0] >= 0)[0]
    ends = pick[has, 1]
    last = ends == grid.size - 1
    out[has[last]] = math.inf if grid[-1] >= MAX_DELAY_S - 1e-12 else grid[-1]
    inner = has[~last]
    if inner.size:
        j = pick[inner, 1]
        out[inner] = bisect(inner, grid[j], grid[j + 1], up=False)
    return out
