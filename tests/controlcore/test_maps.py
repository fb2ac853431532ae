"""Gain maps, every point of a 16 × 16 map against single runs and against ``margins()``.

The map: the paper's strain feedback (``estimate="filtered"``) over kp 0.5–8 N·m/rad and
kv 0.02–3 N·m·s/rad, a 1 rad step for 1.5 s, on a delay-free rig with a 32-bit gauge ADC (so
the single fast runs see the same ideal gauges). It holds stable points, linearly unstable
ones (kv = 0.02: |λ| ≈ 1.002) and points the supervisor faults (chatter, tip deflection):
every kind of point is compared.
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from pydantic import ValidationError

from controlcore.controllers.choice import ControllerChoice
from controlcore.experiment import ExperimentSpec, run_experiment
from controlcore.loop import design_model
from controlcore.maps import Axis, GainMap, MapCancelled, gain_map
from controlcore.margins import closed_loop, margins, spectral_radius

RIG = {"params": {"adc_bits": 32}, "actuator": {"delay_s": 0.0}}
SPEC = ExperimentSpec.model_validate({
    "controller": {"name": "strain_feedback", "gains": {"estimate": "filtered"}},
    "reference": {"kind": "step", "amplitude": 1.0},
    "duration_s": 1.5, "rig": RIG,
})  # fmt: skip
X, Y = ("kp", 0.5, 8.0, 16), ("kv", 0.02, 3.0, 16)
DT = 1e-3


pytestmark = pytest.mark.slow  # 256 margins() scans and 256 single runs: about a minute


@pytest.fixture(scope="module")
def the_map() -> GainMap:
    return gain_map(SPEC, X, Y)


def _gains(m: GainMap, iy: int, ix: int) -> dict[str, float]:
    return {**SPEC.controller.gains, "kp": float(m.xs[ix]), "kv": float(m.ys[iy])}


def _single(gains: dict, engine: str):
    choice = ControllerChoice(name="strain_feedback", gains=gains)
    return run_experiment(SPEC.model_copy(update={"controller": choice}), engine=engine)


def test_the_map_holds_every_kind_of_point(the_map: GainMap) -> None:
    assert the_map.metrics["spectral_radius"].shape == (16, 16)
    assert 0 < np.count_nonzero(~the_map.stable) < 256
    faults = sum(row.count("FAULT") for row in the_map.mode)
    assert 0 < faults < 256


def _rig_models():
    rig = SPEC.rig_config().build(SPEC.rate_hz, "virtual")
    rig.configure()
    design, truth = design_model(rig), rig.model
    rig.close()
    return design, truth


def test_stability_boundary_agrees_with_margins_point_by_point(the_map: GainMap) -> None:
    """Every point: the spectral radius of margins()' own closed loop (``closed_loop`` of the
    controller's ``linear_form``, which margins() reads its spectral radius and stable flag
    from) to 1e-12: the same eigenvalue problem with the states in another order."""
    design, truth = _rig_models()
    for iy in range(16):
        for ix in range(16):
            ctrl = ControllerChoice(name="strain_feedback", gains=_gains(the_map, iy, ix)).build(
                design, DT, delay_s=0.0
            )
            rho = spectral_radius(closed_loop(truth, ctrl.linear_form(), DT, 0.0).A)
            got = the_map.metrics["spectral_radius"][iy, ix]
            assert got == pytest.approx(rho, rel=1e-12), (iy, ix)
            assert bool(the_map.stable[iy, ix]) == (rho < 1.0), (iy, ix)


def test_delay_margin_agrees_with_margins(the_map: GainMap) -> None:
    """margins() itself (its delay scan is ~1 s per point here: a 6 × 6 subgrid, plus every
    point next to the stability boundary): the map's delay margin comes from the same scan,
    bisected 6 times where margins() bisects 16, so it is at most dt/64 below margins()'
    (dt/128 for an unstable loop, whose scan steps by dt/2), never above."""
    design, truth = _rig_models()
    st = the_map.stable
    edge = np.zeros_like(st)  # points with a neighbour across the boundary
    edge[1:] |= st[1:] != st[:-1]
    edge[:-1] |= st[:-1] != st[1:]
    edge[:, 1:] |= st[:, 1:] != st[:, :-1]
    edge[:, :-1] |= st[:, :-1] != st[:, 1:]
    picks = {(iy, ix) for iy in range(0, 16, 3) for ix in range(0, 16, 3)}
    picks |= {(int(a), int(b)) for a, b in np.argwhere(edge)}
    checked = 0
    for iy, ix in sorted(picks):
        ctrl = ControllerChoice(name="strain_feedback", gains=_gains(the_map, iy, ix)).build(
            design, DT, delay_s=0.0
        )
        ref = margins(truth, ctrl, SPEC.rate_hz, 0.0)
        assert ref.stable == bool(st[iy, ix])
        got, want = the_map.metrics["delay_margin_s"][iy, ix], ref.delay_margin_s
        checked += 1
        if math.isinf(want):
            assert math.isinf(got), (iy, ix, got)
            continue
        step = DT / 64 if ref.stable else DT / 128
        assert -1e-12 <= want - got <= step + 1e-12, (iy, ix, got, want)
    assert checked >= 36


def test_time_domain_metrics_agree_with_single_runs(the_map: GainMap) -> None:
    """Points the map ends IDLE: run_experiment(engine="fast") (no supervisor: with no trip
    the torque is the same) gives the same metrics to 1e-9 (see test_batch.py). Points the
    map faults: the loop engine (the real supervisor) faults them too, at the same cycle, for
    the same reason (its numbers included)."""
    faulted = []
    for iy in range(16):
        for ix in range(16):
            g = _gains(the_map, iy, ix)
            if the_map.mode[iy][ix] == "FAULT":
                faulted.append((iy, ix, g))
                continue
            run = _single(g, "fast")
            step = run.metrics["step_true_tip_angle"]
            got = {k: float(v[iy, ix]) for k, v in the_map.metrics.items()}
            for mine, theirs, abs_tol in (("settling_time_s", "settling_time", 0.0),
                                          ("overshoot_pct", "overshoot", 1e-9),
                                          ("rise_time_s", "rise_time", 0.0)):  # fmt: skip
                want = step[theirs]
                if want is None:  # JSON null: inf or nan
                    assert not math.isfinite(got[mine]), (iy, ix, mine)
                else:
                    assert got[mine] == pytest.approx(want, rel=1e-9, abs=abs_tol), (iy, ix)
            assert got["peak_tip_deflection_m"] == pytest.approx(
                run.metrics["peak_true_tip_deflection_m"], rel=1e-9
            )
            tau = run["torque"]
            assert got["torque_rms_nm"] == pytest.approx(math.sqrt(np.mean(tau**2)), rel=1e-9)
            assert got["saturation_fraction"] == pytest.approx(
                float(np.mean(np.abs(run["torque_requested"]) >= 5.0)), abs=1e-12
            )
            assert the_map.reason[iy][ix] == "run complete"
    assert faulted
    for iy, ix, g in faulted:
        run = _single(g, "loop")
        assert run.meta["mode"] == "FAULT", (iy, ix)
        assert the_map.reason[iy][ix] == run.meta["reason"], (iy, ix)
        # the loop's clock is a running sum of periods: equal to ~1e-13
        t_fault = run.transitions[-1]["t"]
        assert the_map.metrics["fault_time_s"][iy, ix] == pytest.approx(t_fault, abs=1e-9)


def test_axes_and_gains_are_checked_by_name() -> None:
    with pytest.raises(ValueError, match="'kq' is not a numeric gain"):
        gain_map(SPEC, ("kq", 0, 1, 4), Y)
    with pytest.raises(ValueError, match="kv: n must be"):
        gain_map(SPEC, X, ("kv", 0.1, 1, 129))
    with pytest.raises(ValueError, match="same gain"):
        gain_map(SPEC, X, ("kp", 0.1, 1.0, 4))
    with pytest.raises(ValueError, match="log axis"):
        Axis("kv", 0.0, 1.0, 4, log=True)
    with pytest.raises(ValidationError) as err:
        gain_map(SPEC, ("g", -1.0, 1.0, 4), Y)  # g below its bound G_MIN
    assert err.value.errors()[0]["loc"] == ("g",)


def test_log_axes_progress_and_cancel() -> None:
    seen: list[float] = []
    small = SPEC.model_copy(update={"duration_s": 0.3})
    m = gain_map(small, ("kp", 0.5, 8.0, 4), ("kv", 0.1, 3.0, 3), log=True, progress=seen.append)
    np.testing.assert_allclose(m.xs, [0.5, 0.5 * 16 ** (1 / 3), 0.5 * 16 ** (2 / 3), 8.0])
    np.testing.assert_allclose(m.ys[1] ** 2, 0.1 * 3.0)  # geometric middle
    assert seen[0] == 0.0 and seen[-1] == 1.0
    assert all(a <= b for a, b in zip(seen, seen[1:], strict=False))
    with pytest.raises(MapCancelled):
        gain_map(small, ("kp", 0.5, 8.0, 4), ("kv", 0.1, 3.0, 3), cancelled=lambda: True)


def test_exports_hold_every_point(the_map: GainMap) -> None:
    text = the_map.to_csv()
    lines = text.strip().split("\n")
    assert len(lines) == 1 + 256
    header = lines[0].split(",")
    assert header[:2] == ["kp", "kv"] and "settling_time_s [s]" in header
    first = dict(zip(header, lines[1].split(","), strict=False))
    assert float(first["kp"]) == 0.5 and float(first["kv"]) == 0.02
    data = np.load(io.BytesIO(the_map.to_npz()))
    np.testing.assert_array_equal(data["spectral_radius"], the_map.metrics["spectral_radius"])
    np.testing.assert_array_equal(data["stable"], the_map.stable)
    js = the_map.to_dict()
    assert len(js["metrics"]["settling_time_s"]) == 16 and js["x"]["name"] == "kp"
