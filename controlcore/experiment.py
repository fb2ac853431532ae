"""One experiment pipeline: ``run_experiment(spec) -> RunResult``.

An ``ExperimentSpec`` names a controller (``ControllerChoice``), a reference
(``ReferenceSpec``), a duration, the loop rate and the simulated rig (``SimRigConfig``). Two
engines run it:

- ``engine="loop"`` (default): the real ``ControlLoop`` — estimator, controller, supervisor,
  sample schema — on a ``SimRig`` in virtual time. What the live rig would do, non-idealities
  (delay, backlash, friction, motor, noise, anti-alias filter) included.
- ``engine="fast"``: ``controlcore.simulate`` (no supervisor, ideal actuator; with noise-free
  gauges one matrix product per step, ADC quantisation ignored). Refuses a rig it does not
  model. ``tests/controlcore/test_experiment.py`` checks it against the loop sample by sample.

``RunResult`` is shaped after python-control's ``TimeResponseData``: ``t`` [s] from the run's
start, named signals (``r["hub_angle"]``) each described by a ``controlcore.signals.Signal``
(unit, kind: true / measured / estimate / command / status / timing), events, supervisor
transitions, metrics (``controlcore.analysis.run_metrics``) and meta. Signal names are the
sample schema's (``hub_angle`` is the encoder's, ``tip_angle`` the gauge estimate) plus, for a
simulated run, the plant's truth as ``true_hub_angle``, ``true_tip_deflection``, ``true_q_0``...
``RunResult.from_rows`` builds one from recorded rows (the server's recorder).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from threadpoolctl import threadpool_limits

from .analysis import json_ready, run_metrics
from .controllers.choice import ControllerChoice
from .loop import ControlLoop, design_model
from .model import FlexLinkModel
from .references import ReferenceSpec
from .signals import SampleSchema, Signal
from .simrig import SimRig, SimRigConfig
from .simulate import SimResult, simulate

__all__ = ["ExperimentSpec", "RunResult", "run_experiment", "TRUE_SIGNALS", "Engine"]

FloatArray = npt.NDArray[np.float64]
Engine = Literal["loop", "fast"]

#: The simulator's truth, logged by both engines (name, unit, description); q_i are added.
TRUE_SIGNALS: tuple[tuple[str, str, str], ...] = (
    ("hub_angle", "rad", "true hub angle θ"),
    ("hub_rate", "rad/s", "true hub rate θ̇"),
    ("tip_deflection", "m", "true tip deflection w(L)"),
    ("tip_angle", "rad", "true tip angle θ + w(L)/(R+L)"),
    ("root_moment", "N m", "true root bending moment M₀"),
)


class ExperimentSpec(BaseModel):
    """One offline experiment: the same JSON as ``flexlab simulate --spec`` reads."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    controller: ControllerChoice
    reference: ReferenceSpec
    duration_s: float = Field(3.0, gt=0.0, le=600.0, description="[s] of virtual time")
    rate_hz: float = Field(1000.0, ge=1.0, le=20_000.0, description="[Hz] loop rate")
    rig: SimRigConfig = Field(default_factory=SimRigConfig, description="the simulated rig")
    seed: int | None = Field(None, description="noise seed (None: the rig's)")
    name: str | None = Field(None, max_length=128)
    description: str | None = Field(None, max_length=2000)

    def rig_config(self) -> SimRigConfig:
        """The rig with the spec's seed applied."""
        return self.rig if self.seed is None else self.rig.updated({"seed": self.seed})


@dataclass
class RunResult:
    """A run: time, named signals with units and kinds, events, transitions, metrics, meta."""

    t: FloatArray  # [s] from the run's start
    signals: dict[str, FloatArray]
    info: dict[str, Signal]
    events: list[dict[str, Any]] = field(default_factory=list)
    transitions: list[dict[str, Any]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> FloatArray:
        if name == "t":
            return self.t
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; have {sorted(self.signals)}") from None

    def __contains__(self, name: object) -> bool:
        return name == "t" or name in self.signals

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.signals)

    def kind(self, kind: str) -> tuple[str, ...]:
        """Names of the signals of one kind ("true", "measured", "estimate", "command"...)."""
        return tuple(n for n, s in self.info.items() if s.kind == kind)

    def to_json(self, fields: Sequence[str] | None = None, decimate: int = 1) -> dict[str, Any]:
        """JSON-ready: every ``decimate``-th sample of ``fields`` (default all); NaN → null."""
        if not (isinstance(decimate, int) and decimate >= 1):
            raise ValueError(f"decimate must be an integer >= 1, got {decimate!r}")
        names = list(self.signals) if fields is None else [f for f in fields if f != "t"]
        missing = [n for n in names if n not in self.signals]
        if missing:
            raise KeyError(f"unknown field(s) {missing}; have {sorted(self.signals)}")
        sl = slice(None, None, decimate)
        return {
            "t": json_ready(self.t[sl].tolist()),
            "signals": {n: json_ready(self.signals[n][sl].tolist()) for n in names},
            "units": {n: self.info[n].unit for n in names},
            "kinds": {n: self.info[n].kind for n in names},
            "decimate": decimate,
            "events": json_ready(self.events),
            "transitions": json_ready(self.transitions),
            "metrics": json_ready(self.metrics),
            "meta": json_ready(self.meta),
        }

    @classmethod
    def from_rows(
        cls,
        schema_or_names: SampleSchema | Sequence[str],
        rows: npt.ArrayLike,
        *,
        reference: dict[str, Any] | None = None,
        events: Sequence[dict[str, Any]] = (),
        transitions: Sequence[dict[str, Any]] = (),
        meta: dict[str, Any] | None = None,
        metrics: bool = True,
    ) -> RunResult:
        """A result from recorded rows (columns per the schema, or named as in a CSV header,
        ``"hub_angle"`` or ``"hub_angle [rad]"``).

        ``t`` becomes time from the first row. Names not in a default ``SampleSchema`` get the
        header's unit (else "") and kind "measured". ``metrics=True`` computes
        ``run_metrics``.
        """
        data = np.asarray(rows, dtype=float)
        units: dict[str, str] = {}
        if isinstance(schema_or_names, SampleSchema):
            names: Sequence[str] = schema_or_names.names
            known = {c.name: c for c in schema_or_names.columns}
        else:
            # A recording's CSV header may carry units: "hub_angle [rad]".
            header = [str(n) for n in schema_or_names]
            names = [n.split(" [", 1)[0].strip() for n in header]
            units = {
                n: h.split(" [", 1)[1].rstrip("]") for n, h in zip(names, header, strict=True)
                if " [" in h
            }  # fmt: skip
            fallback = SampleSchema(
                sum(n.startswith("strain_") for n in names), sum(n.startswith("q_") for n in names)
            )
            known = {c.name: c for c in fallback.columns}
        if data.ndim != 2 or data.shape[1] != len(names):
            raise ValueError(f"rows must have shape (N, {len(names)}), got {data.shape}")
        if "t" not in names:
            raise ValueError("the rows need a 't' column")
        index = {n: k for k, n in enumerate(names)}
        t_col = data[:, index["t"]]
        t = t_col - t_col[0] if t_col.size else t_col.copy()
        signals = {n: data[:, k].copy() for n, k in index.items() if n != "t"}
        info = {n: known.get(n) or Signal(n, units.get(n, ""), "measured", n) for n in signals}
        result = cls(
            t=t,
            signals=signals,
            info=info,
            events=list(events),
            transitions=list(transitions),
            meta={**(meta or {}), "reference": dict(reference or {})},
        )
        if metrics:
            result.metrics = run_metrics(result)
        return result


# --- engines --------------------------------------------------------------------------------
def run_experiment(
    spec: ExperimentSpec | dict[str, Any],
    *,
    engine: Engine = "loop",
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Run ``spec`` (an ExperimentSpec or its JSON dict) and measure it.

    ``progress`` is called with the fraction done (loop engine, every 0.1 s of virtual time).
    Refusals: ``pydantic.ValidationError`` for a malformed spec (locations name the field),
    ``ValueError`` for a rig the fast engine does not model, ``LoopCommandError`` when the loop
    refuses the controller or the reference.
    """
    s = spec if isinstance(spec, ExperimentSpec) else ExperimentSpec.model_validate(spec)
    if engine not in ("loop", "fast"):
        raise ValueError(f"engine must be 'loop' or 'fast', got {engine!r}")
    # One BLAS thread, whatever the process: OpenBLAS sizes its pool from the CPUs a process
    # may use, and a threaded product sums in another order, so the CLI, the server's worker
    # (kept off the loop's CPU) and a script would differ in the last bits. The matrices here
    # are a few dozen states across: a second thread buys nothing.
    with threadpool_limits(limits=1, user_api="blas"):
        result = _run_loop(s, progress) if engine == "loop" else _run_fast(s)
        result.metrics = run_metrics(result)
    return result


def _meta(s: ExperimentSpec, engine: str, rig: SimRig, model: FlexLinkModel) -> dict[str, Any]:
    return {
        "engine": engine,
        "clock": "virtual",
        "name": s.name,
        "duration_s": s.duration_s,
        "rate_hz": s.rate_hz,
        "controller": s.controller.model_dump(mode="json"),
        "reference": s.reference.model_dump(mode="json"),
        "rig": rig.config.model_dump(mode="json"),
        "design_modes": model.n_modes,
        "transport_delay_s": rig.actuator.delay_s,
    }


def _truth(model: FlexLinkModel, states: FloatArray) -> tuple[dict[str, FloatArray], dict]:
    """True signals (``true_*``) of plant states (N, n_states)."""
    signals: dict[str, FloatArray] = {}
    info: dict[str, Signal] = {}
    for name, unit, desc in TRUE_SIGNALS:
        signals[f"true_{name}"] = states @ model.output_matrix(name)[0]
        info[f"true_{name}"] = Signal(f"true_{name}", unit, "true", desc)
    modal = states @ model.output_matrix("modal").T
    for i in range(model.n_modes):
        signals[f"true_q_{i}"] = modal[:, i].copy()
        info[f"true_q_{i}"] = Signal(f"true_q_{i}", "m", "true", f"true modal coordinate {i}")
    return signals, info


def _run_loop(s: ExperimentSpec, progress: Callable[[float], None] | None) -> RunResult:
    rig = s.rig_config().build(s.rate_hz, "virtual")
    rig.record_truth(capacity=int(s.duration_s * s.rate_hz) + 16)
    loop = ControlLoop(
        rig,
        rate_hz=s.rate_hz,
        virtual_time=True,
        ring_seconds=s.duration_s + 1.0,
        controller=s.controller.model_dump(),
        reference=s.reference.model_dump(),
    )
    try:
        loop.run(s.duration_s)
        chunk = 0.1
        done = 0.0
        while done < s.duration_s - 1e-9:
            step = min(chunk, s.duration_s - done)
            loop.run_for(step)
            done += step
            if progress is not None:
                progress(done / s.duration_s)
        loop.run_for(2.0 / s.rate_hz)  # the cycle that sees the duration elapse ends the run
        run = loop.run_info()
        start = int(run["start_seq"])
        end = int(run["end_seq"]) if run["end_seq"] is not None else loop.ring.seq
        # The run's own cycles: its first to the last one still RUNNING (the end row, the
        # first cycle after the run, is left out; the transitions say how it ended).
        rows, _ = loop.ring.read_since(start, max_rows=end - start)
        status = loop.status()
        schema = loop.schema
    finally:
        loop.shutdown()
    result = RunResult.from_rows(schema, rows, metrics=False)
    t_rows = rows[:, schema.index["t"]]
    # The rig logged its true state at every read: match each row to the read of its cycle
    # by time (loop time and plant time both count whole periods from 0).
    log = rig.truth_log()
    k = np.searchsorted(log[:, 0], t_rows - 0.5 / s.rate_hz)
    k_ok = np.minimum(k, max(log.shape[0] - 1, 0))
    if t_rows.size and not (
        log.shape[0] and np.allclose(log[k_ok, 0], t_rows, rtol=0.0, atol=0.25 / s.rate_hz)
    ):
        raise RuntimeError("the sim rig's truth log does not line up with the loop's rows")
    truth, info = _truth(rig.model, log[k_ok, 2:] if t_rows.size else log[:0, 2:])
    result.signals.update(truth)
    result.info.update(info)
    result.transitions = list(status.transitions)
    result.events = [
        {"t": 0.0, "event": "run", "duration_s": s.duration_s},
        {"t": float(len(rows)) / s.rate_hz, "event": "end", "mode": status.mode,
         "reason": status.reason},
    ]  # fmt: skip
    result.meta = {
        **_meta(s, "loop", rig, loop.model),
        "mode": status.mode,
        "reason": status.reason,
        "controller": dict(status.controller),
        "reference": dict(status.reference),
    }
    return result


_FAST_IDEAL = {
    "actuator.delay_s": 0.0,
    "actuator.backlash_rad": 0.0,
    "actuator.coulomb_friction_nm": 0.0,
    "gauge_offset_v": 0.0,
}


def _check_fast(rig: SimRigConfig) -> None:
    for path, ideal in _FAST_IDEAL.items():
        obj: Any = rig
        for part in path.split("."):
            obj = getattr(obj, part)
        if obj != ideal:
            raise ValueError(
                f"rig.{path}={obj!r}: the fast engine models an ideal actuator and sensor "
                "chain; use engine='loop'"
            )
    for name in ("motor", "gauge_filter_hz"):
        if getattr(rig, name) is not None:
            raise ValueError(f"rig.{name}: the fast engine does not model it; use engine='loop'")


def _run_fast(s: ExperimentSpec) -> RunResult:
    cfg = s.rig_config()
    _check_fast(cfg)
    dt = 1.0 / s.rate_hz
    rig = cfg.build(s.rate_hz, "virtual")
    rig.configure()
    model = design_model(rig)
    ctrl = s.controller.build(model, dt, delay_s=0.0)
    # As the loop builds it: a shaper from this controller's closed loop on the design model.
    ref = s.reference.build(model, loop_rate_hz=s.rate_hz, controller=ctrl)
    res = simulate(
        rig.model, ctrl, ref, s.duration_s, dt,
        gauge_noise_v=cfg.gauge_noise_v, adc=cfg.gauge_noise_v > 0, seed=cfg.seed,
    )  # fmt: skip
    rig.close()
    result = _from_sim(res, model)
    result.meta = {
        **_meta(s, "fast", rig, model),
        "mode": "IDLE",
        "reason": "run complete",
        "path": res.meta.get("path"),
        "controller": {"name": ctrl.name, "gains": ctrl.gains.model_dump(mode="json")},
    }
    result.events = [
        {"t": 0.0, "event": "run", "duration_s": s.duration_s},
        {"t": float(res.t.size) * dt, "event": "end", "mode": "IDLE", "reason": "run complete"},
    ]
    return result


def _from_sim(res: SimResult, design: FlexLinkModel) -> RunResult:
    """A SimResult under the sample schema's names (+ the truth as true_*)."""
    n_g, n_m = res.strains.shape[1], res.modal_estimate.shape[1]
    schema = SampleSchema(n_g, n_m)
    p = design.params
    arm = p.hub_radius + p.beam_length
    columns: dict[str, FloatArray] = {
        "hub_angle": res.measured_angle,
        "hub_rate": res.hub_rate_estimate,
        "tip_deflection": res.tip_deflection_estimate,
        "tip_angle": res.measured_angle + res.tip_deflection_estimate / arm,
        "root_moment": res.root_moment_estimate,
        "torque": res.torque,
        "torque_requested": res.torque_requested,
        "reference": res.reference,
        "reference_rate": res.reference_rate,
        "mode": np.ones(res.t.size),
    }
    for j in range(n_g):
        columns[f"strain_{j}"] = res.strains[:, j]
    for i in range(n_m):
        columns[f"q_{i}"] = res.modal_estimate[:, i]
    signals = {n: np.asarray(columns[n], dtype=float) for n in schema.names if n in columns}
    info = {n: schema.signal(n) for n in signals}
    truth = {
        "true_hub_angle": res.hub_angle,
        "true_hub_rate": res.hub_rate,
        "true_tip_deflection": res.tip_deflection,
        "true_tip_angle": res.tip_angle,
        "true_root_moment": res.root_moment,
    }
    for name, unit, desc in TRUE_SIGNALS:
        signals[f"true_{name}"] = np.asarray(truth[f"true_{name}"], dtype=float)
        info[f"true_{name}"] = Signal(f"true_{name}", unit, "true", desc)
    for i in range(res.modal.shape[1]):
        signals[f"true_q_{i}"] = res.modal[:, i].copy()
        info[f"true_q_{i}"] = Signal(f"true_q_{i}", "m", "true", f"true modal coordinate {i}")
    return RunResult(t=res.t.copy(), signals=signals, info=info)
