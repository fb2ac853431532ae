"""Offline closed-loop simulation as fast as the machine allows.

``simulate(model, controller, reference, duration, dt)`` closes the loop

    plant (exact ZOH, ``model``) → encoder + gauges → estimator → controller → saturation

and returns named arrays. The controller sees only a ``Measurement`` (encoder angle, strains and
the estimates built from them), exactly as on the rig.

Two paths compute the same thing:
- With ideal gauges (the default: no noise, no ADC quantisation) everything between the torque
  and the Measurement is linear, so plant, gauge strains, the modal estimate q̂ = (2/h)G⁻¹ε and
  its filtered derivative are folded into one matrix F; a step is one product F·x plus the
  encoder quantisation and the controller. ``tests/controlcore/test_simulate.py`` checks it
  against the general path sample by sample.
- With ``gauge_noise_v``/``adc=True`` the general path runs the sensor models and
  ``controlcore.estimation.Estimator`` each step.

This is the *fast engine* of ``controlcore.experiment.run_experiment(spec, engine="fast")``:
no supervisor, an ideal actuator (no transport delay, backlash, friction or motor). The loop
engine (the real ``ControlLoop`` on a ``SimRig``) models those;
``tests/controlcore/test_experiment.py`` checks the two engines against each other.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from .controllers.base import Controller
from .estimation import Estimator
from .model import FlexLinkModel
from .plant import Plant, replay_states
from .sensors import Encoder, StrainGauges
from .signals import Measurement, Reading, RefSample

__all__ = ["simulate", "SimResult"]

FloatArray = npt.NDArray[np.float64]
ControllerLike = Controller | Callable[[float, Measurement], float] | float | int
_SIGNALS = ("hub_angle", "hub_rate", "tip_deflection", "tip_angle", "root_moment")


@dataclass
class SimResult:
    """Named arrays of one run; index k is time t[k] (the sample the controller acted on).

    True plant signals: hub_angle [rad], hub_rate [rad/s], tip_deflection [m], tip_angle [rad],
    root_moment [N m], modal (N, n_plant_modes) [m]. Sensed: strains (N, n_gauges) [-],
    measured_angle [rad] (encoder). Estimated: modal_estimate (N, n_gauges) [m],
    tip_deflection_estimate [m], hub_rate_estimate [rad/s], root_moment_estimate [N m] (what
    the controller saw). Commands: torque [N m] applied, torque_requested [N m] (before the
    saturation), reference [rad] and its rate.

    ``controlcore.experiment.run_experiment(spec, engine="fast")`` wraps this in a
    ``RunResult`` with the control loop's signal names.
    """

    t: FloatArray
    hub_angle: FloatArray
    hub_rate: FloatArray
    tip_deflection: FloatArray
    tip_angle: FloatArray
    root_moment: FloatArray
    modal: FloatArray
    strains: FloatArray
    measured_angle: FloatArray
    modal_estimate: FloatArray
    tip_deflection_estimate: FloatArray
    torque: FloatArray
    reference: FloatArray
    reference_rate: FloatArray
    meta: dict = field(default_factory=dict)
    hub_rate_estimate: FloatArray = field(default_factory=lambda: np.zeros(0))
    root_moment_estimate: FloatArray = field(default_factory=lambda: np.zeros(0))
    torque_requested: FloatArray = field(default_factory=lambda: np.zeros(0))

    def to_dict(self) -> dict[str, list]:
        """Plain lists, JSON-ready."""
        out: dict[str, list] = {}
        for name in self.__dataclass_fields__:
            if name == "meta":
                continue
            out[name] = np.asarray(getattr(self, name)).tolist()
        return out


def _as_reference(reference) -> tuple[Callable[[float], RefSample] | None, RefSample]:
    """(evaluate, constant): evaluate is None when the reference does not change."""
    if reference is None:
        return None, RefSample()
    if isinstance(reference, bool):
        raise TypeError("reference must not be a bool")
    if isinstance(reference, int | float):
        return None, RefSample(float(reference), 0.0, 0.0)
    if hasattr(reference, "evaluate"):
        return reference.evaluate, RefSample()
    if callable(reference):
        return (lambda t: RefSample(float(reference(t)), 0.0, 0.0)), RefSample()
    raise TypeError("reference must be a Reference, a number, a callable of t, or None")


def _as_control(controller: ControllerLike, dt: float):
    """(fn, takes_reference, reset): fn(m, ref) for a Controller, fn(t, m) for a callable."""
    if isinstance(controller, Controller):
        if not math.isclose(controller.dt, dt, rel_tol=1e-9):
            raise ValueError(f"controller was built for dt={controller.dt} s, simulate uses {dt} s")
        return controller.update, True, controller.reset
    if isinstance(controller, bool):
        raise TypeError("controller must not be a bool")
    if isinstance(controller, int | float):
        torque = float(controller)
        return (lambda t, m: torque), False, (lambda: None)
    if callable(controller):
        return controller, False, (lambda: None)
    raise TypeError(
        "controller must be a Controller, a callable (t, measurement) -> torque, or a number"
    )


def simulate(
    model: FlexLinkModel,
    controller: ControllerLike,
    reference=None,
    duration: float = 5.0,
    dt: float = 1e-3,
    *,
    initial_angle: float = 0.0,
    initial_modal: npt.ArrayLike | None = None,
    gauge_noise_v: float = 0.0,
    adc: bool = False,
    seed: int | None = 0,
    rate_cutoff_rad_s: float = 300.0,
    modal_rate_cutoff_rad_s: float = 600.0,
    torque_limit: float | None = None,
) -> SimResult:
    """Run a closed loop on ``model`` (the plant) for ``duration`` [s] at period ``dt`` [s].

    ``controller``: a Controller, a callable (t, measurement) -> torque [N m], or a constant
    torque. ``reference``: a Reference (``evaluate(t)``), a number [rad], a callable of t, or
    None. The torque is saturated at ``torque_limit`` (default: the rig's).
    """
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be finite and > 0, got {duration}")
    if not (math.isfinite(dt) and 0 < dt <= duration):
        raise ValueError(f"dt must be in (0, duration], got {dt}")
    steps = int(round(duration / dt))
    if steps > 50_000_000:
        raise ValueError("duration/dt exceeds 5e7 steps")
    p = model.params
    limit = float(p.torque_limit if torque_limit is None else torque_limit)
    ref_of = _as_reference(reference)
    control = _as_control(controller, dt)
    control[2]()
    plant = Plant(model, dt)
    plant.reset(initial_angle, _pad_modal(model, initial_modal))
    ideal = gauge_noise_v == 0.0 and not adc
    runner = _run_linear if ideal else _run_general
    return runner(
        model, plant, control, ref_of, steps, dt, limit,
        gauge_noise_v=gauge_noise_v, seed=seed,
        rate_cutoff=rate_cutoff_rad_s, modal_rate_cutoff=modal_rate_cutoff_rad_s,
    )  # fmt: skip


def _pad_modal(model: FlexLinkModel, initial_modal) -> FloatArray | None:
    if initial_modal is None:
        return None
    given = np.atleast_1d(np.asarray(initial_modal, dtype=float))
    q = np.zeros(model.n_modes)
    q[: min(given.size, model.n_modes)] = given[: model.n_modes]
    return q


def _true_outputs(model: FlexLinkModel) -> FloatArray:
    """Rows of the true signals logged each step (see _SIGNALS, then modal q)."""
    rows = [model.output_matrix(name) for name in _SIGNALS]
    rows.append(model.output_matrix("modal"))
    return np.vstack(rows)


def _run_linear(
    model, plant, control, ref_of, steps, dt, limit, *, rate_cutoff, modal_rate_cutoff, **_
):
    """Fast path: one matrix product per step (ideal gauges, quantised encoder).

    Two buffers alternate as "this cycle" and "next cycle", each with a Measurement whose
    arrays are views into it, so the hot loop creates no arrays. The loop logs only scalars
    (torque, encoder angle, reference); the state trajectory is replayed from the torques
    afterwards in a few matrix products (``plant.replay_states``), and every logged signal is a
    linear function of it.
    """
    p = model.params
    est = Estimator(
        model, dt, rate_cutoff_rad_s=rate_cutoff, modal_rate_cutoff_rad_s=modal_rate_cutoff
    )
    dec = est.decoupler
    ng, nm = dec.positions.size, dec.n_modes
    ns = model.n_states
    S = model.output_matrix("strain")  # (ng, ns) true strains at the gauges
    E = dec.estimator_matrix  # q̂ = E ε
    aq, bq = est.modal_rate_filter.a, est.modal_rate_filter.b
    # Layout of one buffer x: [s | u | q̂ | q̂̇ | ε | ŵ(L) | M̂₀]
    i_u, i_q = ns, ns + 1
    i_qd = i_q + nm
    i_eps = i_qd + nm
    i_tip = i_eps + ng
    i_mom = i_tip + 1
    width = i_mom + 1
    F = np.zeros((width, width))
    F[:ns, :ns] = plant.Phi  # s' = Φ s + Γ u
    F[:ns, i_u] = plant.Gamma[:, 0]
    SF = S @ F[:ns, : i_u + 1]  # ε' = S s'
    QF = E @ SF  # q̂' = E ε'
    F[i_eps : i_eps + ng, : i_u + 1] = SF
    F[i_q : i_q + nm, : i_u + 1] = QF
    F[i_qd : i_qd + nm, : i_u + 1] = bq * QF  # q̂̇' = a q̂̇ + b (q̂' − q̂)
    F[i_qd : i_qd + nm, i_q : i_q + nm] = -bq * np.eye(nm)
    F[i_qd : i_qd + nm, i_qd : i_qd + nm] = aq * np.eye(nm)
    F[i_tip, : i_u + 1] = est.tip_row @ QF
    F[i_mom, : i_u + 1] = est.moment_row @ QF
    cur, nxt = np.zeros(width), np.zeros(width)
    m, m_next = (
        Measurement(
            strains=b[i_eps : i_eps + ng], modal=b[i_q : i_q + nm], modal_rate=b[i_qd : i_qd + nm]
        )
        for b in (cur, nxt)
    )
    # Initial buffer: outputs consistent with s0, rate filters primed (zero rate).
    s0 = plant.state.copy()
    cur[:ns] = s0
    cur[i_eps : i_eps + ng] = S @ s0
    cur[i_q : i_q + nm] = E @ cur[i_eps : i_eps + ng]
    cur[i_tip] = est.tip_row @ cur[i_q : i_q + nm]
    cur[i_mom] = est.moment_row @ cur[i_q : i_q + nm]
    zeros = bytes(8 * steps)
    torque, angle, refv, refr, rates, wanted = (array("d", zeros) for _ in range(6))
    res = Encoder(p.encoder_counts_per_rev).resolution
    arm = p.hub_radius + p.beam_length
    ah, bh = est.hub_rate_filter.a, est.hub_rate_filter.b
    theta_prev = math.floor(s0[0] / res + 1e-9) * res
    rate = 0.0
    dot, floor, isfinite = np.dot, math.floor, math.isfinite
    evaluate, r = ref_of
    fn, takes_ref, _ = control
    for k in range(steps):
        t = k * dt
        theta = floor(cur.item(0) / res + 1e-9) * res
        rate = ah * rate + bh * (theta - theta_prev)
        theta_prev = theta
        # Plain floats for the controller: numpy scalars make its arithmetic ~5x slower.
        tip = cur.item(i_tip)
        m.t = t
        m.hub_angle = theta
        m.hub_rate = rate
        m.tip_deflection = tip
        m.tip_angle = theta + tip / arm
        m.root_moment = cur.item(i_mom)
        if evaluate is not None:
            r = evaluate(t)
        u = fn(m, r) if takes_ref else fn(t, m)
        wanted[k] = u
        u = 0.0 if not isfinite(u) else (limit if u > limit else (-limit if u < -limit else u))
        cur[i_u] = u
        torque[k] = u
        angle[k] = theta
        rates[k] = rate
        refv[k] = r.value
        refr[k] = r.rate
        dot(F, cur, out=nxt)
        cur, nxt, m, m_next = nxt, cur, m_next, m
    u_log = np.frombuffer(torque, dtype=float)
    states = replay_states(plant.Phi, plant.Gamma, s0, u_log)
    true = states @ _true_outputs(model).T
    strains = states @ S.T
    modal_estimate = strains @ E.T
    return SimResult(
        hub_rate_estimate=np.frombuffer(rates, dtype=float),
        root_moment_estimate=modal_estimate @ est.moment_row,
        torque_requested=np.frombuffer(wanted, dtype=float),
        t=np.arange(steps) * dt,
        hub_angle=true[:, 0].copy(),
        hub_rate=true[:, 1].copy(),
        tip_deflection=true[:, 2].copy(),
        tip_angle=true[:, 3].copy(),
        root_moment=true[:, 4].copy(),
        modal=true[:, 5:].copy(),
        strains=strains,
        measured_angle=np.frombuffer(angle, dtype=float),
        modal_estimate=modal_estimate,
        tip_deflection_estimate=modal_estimate @ est.tip_row,
        torque=u_log,
        reference=np.frombuffer(refv, dtype=float),
        reference_rate=np.frombuffer(refr, dtype=float),
        meta={"dt": dt, "path": "linear", "n_modes": model.n_modes},
    )


def _run_general(
    model,
    plant,
    control,
    ref_of,
    steps,
    dt,
    limit,
    *,
    gauge_noise_v,
    seed,
    rate_cutoff,
    modal_rate_cutoff,
):
    """General path: sensor models and the Estimator each step."""
    p = model.params
    est = Estimator(
        model, dt, rate_cutoff_rad_s=rate_cutoff, modal_rate_cutoff_rad_s=modal_rate_cutoff
    )
    ng, nm = est.decoupler.positions.size, est.n_modal
    gauges = StrainGauges(p, noise_v=gauge_noise_v, seed=seed)
    encoder = Encoder(p.encoder_counts_per_rev)
    S = model.output_matrix("strain")
    C_true = _true_outputs(model)
    true = np.empty((steps, C_true.shape[0]))
    strains = np.empty((steps, ng))
    qhat = np.empty((steps, nm))
    tip_hat = np.empty(steps)
    rate_hat = np.empty(steps)
    moment_hat = np.empty(steps)
    wanted = np.empty(steps)
    meas_angle = np.empty(steps)
    torque = np.empty(steps)
    refv = np.empty(steps)
    refr = np.empty(steps)
    reading = Reading(t=0.0, hub_angle=0.0, strains=np.zeros(ng))
    evaluate, r = ref_of
    fn, takes_ref, _ = control
    for k in range(steps):
        t = k * dt
        s = plant.state
        counts = encoder.counts(s[0])
        volts = gauges.to_volts(S @ s)
        reading.t = t
        reading.encoder_counts = counts
        reading.hub_angle = encoder.angle(counts)
        reading.gauge_volts = volts
        reading.strains = gauges.to_strain(volts)
        m = est.update(reading)
        if evaluate is not None:
            r = evaluate(t)
        u = fn(m, r) if takes_ref else fn(t, m)
        wanted[k] = u
        u = 0.0 if not math.isfinite(u) else max(-limit, min(limit, u))
        true[k] = C_true @ s
        strains[k] = reading.strains
        qhat[k] = m.modal
        tip_hat[k] = m.tip_deflection
        rate_hat[k] = m.hub_rate
        moment_hat[k] = m.root_moment
        meas_angle[k] = reading.hub_angle
        torque[k] = u
        refv[k] = r.value
        refr[k] = r.rate
        plant.step(u)
    return SimResult(
        t=np.arange(steps) * dt,
        hub_angle=true[:, 0],
        hub_rate=true[:, 1],
        tip_deflection=true[:, 2],
        tip_angle=true[:, 3],
        root_moment=true[:, 4],
        modal=true[:, 5:],
        strains=strains,
        measured_angle=meas_angle,
        modal_estimate=qhat,
        tip_deflection_estimate=tip_hat,
        torque=torque,
        reference=refv,
        reference_rate=refr,
        meta={"dt": dt, "path": "general", "n_modes": model.n_modes},
        hub_rate_estimate=rate_hat,
        root_moment_estimate=moment_hat,
        torque_requested=wanted,
    )
