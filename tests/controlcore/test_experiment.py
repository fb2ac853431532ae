"""One experiment pipeline: ExperimentSpec → run_experiment → RunResult → run_metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError

from controlcore.analysis import run_metrics, step_metrics
from controlcore.controllers.choice import ControllerChoice, controller_names
from controlcore.experiment import ExperimentSpec, RunResult, run_experiment
from controlcore.model import FlexLinkModel
from controlcore.signals import SampleSchema

# A 32-bit gauge ADC: its quantum (20 V / 2³², 3.6e-12 of strain at 1312.5 V per unit strain)
# is far below anything the controllers react to, so both engines see ideal gauges; no
# transport delay (the fast engine models none), whatever the default rig's is.
IDEAL_RIG = {"params": {"adc_bits": 32}, "actuator": {"delay_s": 0.0}}
STEP = {"kind": "step", "amplitude": 1.57}


def _spec(**kw) -> dict:
    return {"controller": {"name": "strain_feedback"}, "reference": STEP, "duration_s": 2.0,
            "rig": IDEAL_RIG, **kw}  # fmt: skip


@pytest.fixture(scope="module")
def both_engines() -> tuple[RunResult, RunResult]:
    spec = ExperimentSpec.model_validate(_spec())
    return run_experiment(spec, engine="loop"), run_experiment(spec, engine="fast")


def test_loop_and_fast_engines_agree_sample_by_sample(both_engines) -> None:
    """The loop engine (ControlLoop + SimRig + supervisor, virtual time) and the fast engine
    (simulate's one-matrix-product path) compute the same closed loop. Tolerances: the
    encoder angle is identical (same counts: the plant states differ by ~1e-10 rad, far from
    a count edge); the gauges differ by at most one 32-bit ADC quantum (half of it from the
    rounding, the fast path has no ADC, and the rest from the plants' own ~1e-10 drift); those
    2e-12 of strain reach the torque through M̂₀ (≈ 6e3 N·m per unit
    strain, times g = 1) as ~1e-8 N·m, and the stable loop does not grow them, so 1e-7 N·m and
    1e-8 rad leave a 10x margin. A real difference (one cycle of delay, another estimator
    filter) moves the torque by > 1e-2 N·m."""
    loop, fast = both_engines
    assert len(loop) == len(fast) == 2000
    # loop time is a running sum of periods, the fast engine's k·dt: equal to rounding
    np.testing.assert_allclose(loop.t, fast.t, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(loop["hub_angle"], fast["hub_angle"])
    np.testing.assert_array_equal(loop["hub_rate"], fast["hub_rate"])
    lsb_strain = 20.0 / 2**32 / FlexLinkModel().params.strain_to_volts
    for j in range(3):
        assert np.max(np.abs(loop[f"strain_{j}"] - fast[f"strain_{j}"])) <= lsb_strain
    assert np.max(np.abs(loop["torque"] - fast["torque"])) < 1e-7
    for name in ("tip_angle", "true_hub_angle", "true_tip_angle"):
        assert np.max(np.abs(loop[name] - fast[name])) < 1e-8, name
    assert np.max(np.abs(loop["true_tip_deflection"] - fast["true_tip_deflection"])) < 1e-8
    # and they moved: a real step, so the comparison compares something
    assert np.max(np.abs(loop["true_tip_deflection"])) > 0.02


def test_engines_give_the_same_metrics(both_engines) -> None:
    loop, fast = both_engines
    a, b = loop.metrics["step_true_tip_angle"], fast.metrics["step_true_tip_angle"]
    assert a["settling_time"] == pytest.approx(b["settling_time"], abs=1e-3)
    assert a["overshoot"] == pytest.approx(b["overshoot"], abs=1e-6)
    assert loop.meta["engine"] == "loop" and fast.meta["engine"] == "fast"


def test_run_result_names_units_kinds_and_json(both_engines) -> None:
    loop, _ = both_engines
    assert loop.info["hub_angle"].kind == "measured" and loop.info["hub_angle"].unit == "rad"
    assert loop.info["tip_angle"].kind == "estimate"
    assert loop.info["torque"].kind == "command"
    assert set(loop.kind("true")) >= {"true_hub_angle", "true_tip_deflection", "true_q_4"}
    doc = loop.to_json(["hub_angle", "torque"], decimate=10)
    text = json.dumps(doc, allow_nan=False)  # metrics and all: JSON-ready
    back = json.loads(text)
    assert len(back["t"]) == len(back["signals"]["torque"]) == 200
    assert back["units"] == {"hub_angle": "rad", "torque": "N m"}
    assert back["metrics"] == json.loads(json.dumps(loop.metrics))
    with pytest.raises(KeyError, match="nope"):
        loop.to_json(["nope"])


def test_from_rows_rebuilds_a_recorded_run(both_engines) -> None:
    """What the recorder does with its CSV: same rows, same metrics as the live result."""
    loop, _ = both_engines
    schema = SampleSchema(3, 3)
    rows = np.column_stack([loop.t + 12.5] + [loop[n] for n in schema.names[1:]])
    rec = RunResult.from_rows(list(schema.names), rows, reference=STEP)
    assert rec.t[0] == 0.0 and rec.t[-1] == pytest.approx(loop.t[-1])
    a, b = rec.metrics["step_hub_angle"], loop.metrics["step_hub_angle"]
    # same samples; t only differs by the rounding of adding and removing 12.5 s
    for key in ("settling_time", "rise_time", "overshoot", "final_value"):
        assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-9), key
    assert "true_hub_angle" not in rec and "step_true_tip_angle" not in rec.metrics
    # a CSV header with units names the same columns
    header = [f"{n} [{schema.unit(n)}]" for n in schema.names] + ["extra [V]"]
    csv_rec = RunResult.from_rows(header, np.column_stack([rows, rows[:, 1]]), reference=STEP)
    assert csv_rec.metrics == rec.metrics
    assert csv_rec.info["extra"].unit == "V" and csv_rec.info["hub_angle"].kind == "measured"


def test_run_metrics_honour_offset_and_start() -> None:
    """A step from offset 0.3 to 0.3 + 0.5 starting at 0.4 s: target, initial and timing are
    the reference's, as a hand call of step_metrics with them gives."""
    ref = {"kind": "step", "amplitude": 0.5, "offset": 0.3, "start": 0.4}
    res = run_experiment(_spec(controller={"name": "joint_pd"}, reference=ref), engine="fast")
    m = res.metrics["step_true_hub_angle"]
    hand = step_metrics(res.t, res["true_hub_angle"], 0.8, initial=0.3, t_step=0.4)
    assert m["target"] == 0.8 and m["initial"] == 0.3
    err = res["reference"] - res["tip_angle"]
    assert res.metrics["rms_tracking_error_tip_rad"] == pytest.approx(np.sqrt(np.mean(err**2)))
    assert m["settling_time"] == pytest.approx(hand.settling_time)
    assert m["rise_time"] == pytest.approx(hand.rise_time)
    # the settling time counts from the step (0.4 s), not from the record's start
    assert m["rise_time"] < 1.0 and res.t[np.argmax(res["true_hub_angle"] > 0.35)] > 0.4


@pytest.mark.parametrize(
    "ref",
    [
        {"kind": "sine", "amplitude": 0.2, "frequency_hz": 0.25, "offset": 0.1},
        {"kind": "square", "amplitude": 0.2, "frequency_hz": 0.25},
        {"kind": "chirp", "amplitude": 0.2, "f0_hz": 0.1, "f1_hz": 0.4, "duration": 6.0},
    ],
)
def test_tracking_metrics_for_periodic_references(ref: dict) -> None:
    """Issue 14 item 3: tracking metrics exist for sine, square and chirp, from the angle
    signals against the reference. Strain feedback follows a 0.1-0.4 Hz signal (it settles
    a step in 1 s): first-harmonic gain near 1 and an rms error well under the amplitude
    (a square's corners keep it larger)."""
    res = run_experiment(_spec(reference=ref, duration_s=8.0), engine="fast")
    m = res.metrics
    assert "metrics_error" not in m, m.get("metrics_error")
    for name in ("hub_angle", "tip_angle", "true_tip_angle"):
        tr = m[f"tracking_{name}"]
        bound = {"sine": 0.1, "chirp": 0.5, "square": 0.8}[ref["kind"]]  # measured 0.08/0.10/0.73
        assert 0.0 < tr["rms_error"] < bound * ref["amplitude"]
        assert 0.7 < tr["gain"] < 1.3
    if ref["kind"] == "sine":
        # skips the first period (the transient); the fit takes the offset, not an error
        assert m["tracking_hub_angle"]["analysed_from_s"] == pytest.approx(4.0)


def test_passivity_sine_tracks_the_amplitude_not_22_percent_more() -> None:
    """Issue 14: the CLI preset now runs Fig. 10's law. The tip angle's first-harmonic gain
    is 1.07 (README Fig. 10: 0.021 rad max error on 0.2617), where the old default law gave
    1.23 (0.32 rad peaks)."""
    from controlcore.experiments import SPECS

    spec = SPECS["passivity_pid_sine"].model_copy(update={"duration_s": 8.0})
    res = run_experiment(spec)
    tr = res.metrics["tracking_true_tip_angle"]
    assert 0.97 < tr["gain"] < 1.12
    late = res.t > 4.0
    assert np.max(np.abs(res["true_tip_angle"][late])) < 1.15 * 0.2617


def test_fast_engine_refuses_what_it_does_not_model() -> None:
    spec = _spec(rig={"actuator": {"delay_s": 0.001}})
    with pytest.raises(ValueError, match="actuator.delay_s"):
        run_experiment(spec, engine="fast")
    with pytest.raises(ValueError, match="engine"):
        run_experiment(_spec(), engine="warp")  # type: ignore[arg-type]


def test_fractional_delay_reaches_the_loop_engine() -> None:
    """0.5 ms of transport delay is neither 0 nor a whole period: the torque arrives half a
    cycle late, so the closed loop differs from both neighbours."""
    runs = {
        d: run_experiment(
            _spec(controller={"name": "joint_pd"}, duration_s=0.5, rig={"actuator": {"delay_s": d}})
        )  # fmt: skip
        for d in (0.0, 0.0005, 0.001)
    }
    tip = {d: r["true_tip_deflection"] for d, r in runs.items()}
    assert runs[0.0005].meta["transport_delay_s"] == 0.0005
    assert np.max(np.abs(tip[0.0005] - tip[0.0])) > 1e-5
    assert np.max(np.abs(tip[0.0005] - tip[0.001])) > 1e-5


def test_spec_errors_name_the_field() -> None:
    with pytest.raises(ValidationError) as info:
        ExperimentSpec.model_validate(_spec(controller={"name": "strain_feedback",
                                                        "gains": {"kp": -1}}))  # fmt: skip
    assert info.value.errors()[0]["loc"] == ("controller", "gains", "kp")
    with pytest.raises(ValidationError) as info:
        ExperimentSpec.model_validate(_spec(controller={"name": "pid9000"}))
    err = info.value.errors()[0]
    assert err["loc"] == ("controller", "name") and "strain_feedback" in err["msg"]
    with pytest.raises(ValidationError) as info:
        ExperimentSpec.model_validate(_spec(reference={"kind": "zigzag"}))
    assert info.value.errors()[0]["loc"][0] == "reference"
    with pytest.raises(ValidationError) as info:
        ExperimentSpec.model_validate(_spec(duration_s=0))
    assert info.value.errors()[0]["loc"] == ("duration_s",)


def test_controller_choice_builds_with_defaults_for_omitted_gains() -> None:
    model = FlexLinkModel()
    c = ControllerChoice(name="strain_feedback", gains={"kp": 2.5})
    ctrl = c.build(model, 1e-3)
    assert ctrl.gains.kp == 2.5
    assert ctrl.gains.kv == ControllerChoice(name="strain_feedback").resolved_gains().kv
    assert set(controller_names()) >= {"joint_pd", "lqr", "passivity_pid", "strain_feedback"}
    assert ControllerChoice.model_validate({"name": "lqr", "gains": None}).gains == {}
    assert c.build(model, 1e-3, delay_s=0.0015).delay_s == 0.0015  # the rig's known delay


def test_run_metrics_of_a_short_record_do_not_raise() -> None:
    rec = RunResult.from_rows(["t", "hub_angle"], np.array([[0.0, 0.0]]), reference=STEP)
    assert rec.metrics == {"n_samples": 1}
    assert run_metrics(rec) == {"n_samples": 1}


def test_with_gauge_noise_both_engines_run_the_same_sensor_chain_bit_for_bit() -> None:
    """With noise the fast engine takes simulate's general path: the same StrainGauges (seeded
    alike, 16-bit ADC), Estimator and law as the loop on the SimRig, so every sample is equal;
    another seed gives other noise and another torque."""
    spec = _spec(
        duration_s=0.5, rig={"gauge_noise_v": 0.005, "actuator": {}}, seed=7
    )  # {}: ideal actuator
    loop, fast = run_experiment(spec), run_experiment(spec, engine="fast")
    for name in ("hub_angle", "strain_0", "torque", "true_tip_angle"):
        np.testing.assert_array_equal(loop[name], fast[name])
    other = run_experiment({**spec, "seed": 8}, engine="fast")
    assert np.max(np.abs(other["torque"] - fast["torque"])) > 1e-3


def test_controlcore_imports_no_plotting_hw_or_server() -> None:
    import subprocess
    import sys

    code = (
        "import sys, controlcore, controlcore.experiment, controlcore.experiments; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('matplotlib', 'hw', 'server')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_same_spec_gives_identical_metrics_twice_and_a_fault_is_reported() -> None:
    """What the cross-entry-point test relies on: a virtual-time run's metrics are a function
    of the spec alone (no loop timing in them). A run the supervisor stops says so."""
    spec = _spec(duration_s=0.5, rig={"gauge_noise_v": 0.005})
    a, b = run_experiment(spec), run_experiment(spec)
    assert a.metrics == b.metrics and "timing" not in a.metrics
    assert json.loads(json.dumps(a.metrics, allow_nan=False)) == a.metrics
    crash = run_experiment(
        _spec(controller={"name": "open_loop", "gains": {"profile": "constant", "amplitude": 5.0}},
              reference={"kind": "step", "amplitude": 0.0}, duration_s=3.0)
    )  # fmt: skip
    assert crash.meta["mode"] == "FAULT" and "tip deflection" in crash.meta["reason"]
    assert crash.transitions[-1]["to"] == "FAULT"
    assert len(crash) < 100 and crash.events[-1]["mode"] == "FAULT"
