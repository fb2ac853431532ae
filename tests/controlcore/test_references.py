"""References: pure functions of time with consistent derivatives, validated at construction."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from pydantic import ValidationError

from controlcore.references import (
    MAX_AMPLITUDE_RAD,
    Chirp,
    MinimumJerk,
    Ramp,
    Reference,
    Sampled,
    Shaped,
    Sine,
    Square,
    Step,
    Trapezoid,
    make_reference,
    reference_schema,
)
from controlcore.shaping import zv_shaper


def _derivative_errors(
    ref: Reference, t0: float, t1: float, h: float = 1e-5
) -> tuple[float, float]:
    """Max |rate − d(value)/dt| and |accel − d(rate)/dt| by central differences on [t0, t1]."""
    ts = np.linspace(t0, t1, 97)
    err_rate = err_acc = 0.0
    for t in ts:
        lo, mid, hi = ref(t - h), ref(t), ref(t + h)
        err_rate = max(err_rate, abs((hi.value - lo.value) / (2 * h) - mid.rate))
        err_acc = max(err_acc, abs((hi.rate - lo.rate) / (2 * h) - mid.accel))
    return err_rate, err_acc


@pytest.mark.parametrize(
    "ref",
    [
        Sine(0.5, 1.3, phase=0.2, offset=0.1, start=0.3),
        Chirp(0.4, 0.5, 5.0, 4.0, start=0.2),
        MinimumJerk(1.57, 1.2, start=0.1),
        Sampled(np.linspace(0, 2, 41), np.sin(np.linspace(0, 2, 41)), method="spline"),
    ],
    ids=["sine", "chirp", "minimum_jerk", "sampled_spline"],
)
def test_rate_and_accel_are_the_derivatives_of_the_value(ref: Reference) -> None:
    # Central differences with h = 1e-5 s have truncation error ~h²·|r'''| and round-off
    # ~1e-16/h; for these signals (|r'''| < 1e4 rad/s³) both stay below 1e-3 in rate and accel.
    # The window avoids the corners at start/end, where derivatives legitimately jump.
    t0 = ref.start + 0.01
    t1 = min(ref.end_time, ref.start + 3.0) - 0.01
    err_rate, err_acc = _derivative_errors(ref, t0, t1)
    assert err_rate < 1e-3
    assert err_acc < 1e-3


def test_the_example_specs_of_the_issue_work() -> None:
    step = make_reference({"kind": "step", "amplitude": 1.57})
    assert step(0.0).value == pytest.approx(1.57)  # the step happens at start = 0
    assert (step(0.5).rate, step(0.5).accel) == (0.0, 0.0)
    sine = make_reference({"kind": "sine", "amplitude": 0.2617, "frequency_hz": 0.318})
    quarter = 1.0 / (4 * 0.318)
    assert sine(quarter).value == pytest.approx(0.2617, rel=1e-9)
    assert sine(0.0).rate == pytest.approx(0.2617 * 2 * math.pi * 0.318, rel=1e-9)


def test_before_start_the_reference_rests_at_its_offset() -> None:
    for ref in (Step(1.0, offset=0.2, start=1.0), Sine(0.3, 2.0, offset=0.2, start=1.0)):
        s = ref(0.5)
        assert (s.value, s.rate, s.accel) == (0.2, 0.0, 0.0)


def test_evaluation_is_pure_whatever_the_order() -> None:
    ref = Shaped(Trapezoid(1.0, 2.0, 8.0), zv_shaper(20.0, 0.01))
    ts = np.linspace(0, 2, 50)
    forward = [ref(t).value for t in ts]
    backward = [ref(t).value for t in ts[::-1]][::-1]
    assert forward == backward


def test_trapezoid_respects_its_limits_and_ends_at_rest() -> None:
    ref = Trapezoid(1.5, max_velocity=2.0, max_acceleration=5.0, start=0.1)
    v, r, a = ref.sample(np.linspace(0, ref.end_time + 0.5, 3001))
    # 1e-12 slack: floating-point rounding of the piecewise formulas.
    assert np.max(np.abs(r)) <= 2.0 + 1e-12
    assert np.max(np.abs(a)) <= 5.0 + 1e-12
    assert v[-1] == pytest.approx(1.5, abs=1e-12)
    assert r[-1] == 0.0
    # Duration of a trapezoid: d/v + v/a = 0.75 + 0.4 s.
    assert ref.duration == pytest.approx(1.5 / 2.0 + 2.0 / 5.0)
    # Too short to reach the velocity limit: a triangle of 2·sqrt(d/a).
    tri = Trapezoid(0.2, max_velocity=2.0, max_acceleration=5.0)
    assert tri.duration == pytest.approx(2 * math.sqrt(0.2 / 5.0))
    assert max(abs(tri(t).rate) for t in np.linspace(0, tri.duration, 200)) < 2.0


def test_ramp_and_square_and_minimum_jerk_shapes() -> None:
    ramp = Ramp(1.0, 2.0)
    assert ramp(1.0).value == pytest.approx(0.5)
    assert ramp(1.0).rate == pytest.approx(0.5)
    assert ramp(3.0).value == pytest.approx(1.0) and ramp(3.0).rate == 0.0
    sq = Square(0.3, 2.0, offset=0.1)
    assert sq(0.1).value == pytest.approx(0.4)
    assert sq(0.3).value == pytest.approx(-0.2)
    mj = MinimumJerk(1.0, 1.0)
    assert mj(0.5).value == pytest.approx(0.5)
    assert mj(0.5).rate == pytest.approx(1.875)  # peak speed of 10s³−15s⁴+6s⁵ is 15/8
    assert mj(1.0).value == pytest.approx(1.0) and mj(1.0).rate == 0.0


def test_sampled_waveform_interpolates_and_holds_the_ends() -> None:
    ref = Sampled([0.0, 1.0, 2.0], [0.0, 0.5, 0.5], start=1.0)
    assert ref(1.5).value == pytest.approx(0.25)
    assert ref(2.5).value == pytest.approx(0.5)
    assert ref(10.0).value == pytest.approx(0.5) and ref(10.0).rate == 0.0
    with pytest.raises(ValueError, match="strictly increasing"):
        Sampled([0.0, 1.0, 1.0], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        Sampled([0.0, 1.0], [0.0, math.nan])


def test_periodic_signals_stop_after_their_duration() -> None:
    sine = Sine(0.3, 1.0, offset=0.05, duration=2.0)
    assert sine(1.25).value == pytest.approx(0.05 + 0.3)
    assert sine(2.5).value == pytest.approx(0.05)
    assert sine.end_time == pytest.approx(2.0)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: Step(math.nan), "finite"),
        (lambda: Step(MAX_AMPLITUDE_RAD * 1.01), "2π"),
        (lambda: Sine(0.1, 500.0), "below half the loop rate"),
        (lambda: Sine(0.1, 60.0, loop_rate_hz=100.0), "below half the loop rate"),
        (lambda: Sine(0.1, 0.0), "frequency_hz"),
        (lambda: Step(0.1, start=-1.0), "start"),
        (lambda: MinimumJerk(1.0, 0.0), "duration"),
        (lambda: Trapezoid(1.0, math.inf), "max_velocity"),
    ],
)
def test_invalid_parameters_are_refused_on_construction(
    build: Callable[[], Reference], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        build()


def test_specs_are_validated_at_the_edge() -> None:
    with pytest.raises(ValidationError):
        make_reference({"kind": "step", "amplitude": 10.0})  # beyond 2π
    with pytest.raises(ValidationError):
        make_reference({"kind": "step", "amplitude": 1.0, "colour": "red"})  # unknown field
    with pytest.raises(ValidationError):
        make_reference({"kind": "warp", "amplitude": 1.0})  # unknown kind
    with pytest.raises(ValidationError):
        make_reference({"kind": "sampled", "times": [0, 1, 2], "values": [0, 1]})
    with pytest.raises(ValueError, match="half the loop rate"):
        make_reference({"kind": "sine", "amplitude": 0.1, "frequency_hz": 30.0}, loop_rate_hz=50.0)
    schema = reference_schema()
    assert "discriminator" in schema and schema["discriminator"]["propertyName"] == "kind"


@pytest.mark.parametrize(
    "spec",
    [
        {"kind": "ramp", "amplitude": 1.0, "duration": 2.0},
        {"kind": "trapezoid", "amplitude": 1.0, "max_velocity": 1.0, "max_acceleration": 4.0},
        {"kind": "square", "amplitude": 0.2, "frequency_hz": 0.5},
        {"kind": "chirp", "amplitude": 0.1, "f0_hz": 0.1, "f1_hz": 2.0, "duration": 5.0},
        {"kind": "minimum_jerk", "amplitude": -1.0, "duration": 1.5},
        {"kind": "sampled", "times": [0, 1, 2], "values": [0, 0.3, 0.1], "method": "spline"},
    ],
)
def test_every_kind_builds_from_a_spec(spec: dict) -> None:
    ref = make_reference(spec)
    assert ref.kind == spec["kind"]
    s = ref(0.7)
    assert all(math.isfinite(x) for x in (s.value, s.rate, s.accel))


def test_a_shaper_field_wraps_the_reference_and_keeps_its_final_value() -> None:
    ref = make_reference({"kind": "step", "amplitude": 1.2, "shaper": "zvd"})
    assert isinstance(ref, Shaped)
    assert sum(ref.shaper.amplitudes) == pytest.approx(1.0, abs=1e-12)
    assert ref(ref.end_time + 0.01).value == pytest.approx(1.2, abs=1e-12)
    # The shaped step rises in three stairs: below the target until the last impulse.
    assert ref(ref.shaper.times[-1] - 1e-4).value < 1.2


def test_the_shaper_design_point_can_be_given_in_the_spec() -> None:
    ref = make_reference(
        {"kind": "step", "amplitude": 0.2, "shaper": "zv", "shaper_frequency_hz": 2.0,
         "shaper_damping": 0.0}
    )  # fmt: skip
    assert isinstance(ref, Shaped)
    # Undamped ZV: two equal impulses half a period (0.25 s at 2 Hz) apart.
    assert ref.shaper.times == pytest.approx((0.0, 0.25))
    assert ref.shaper.amplitudes == pytest.approx((0.5, 0.5))


def test_shaping_does_not_import_references() -> None:
    # The old references <-> shaping circle was hidden by function-level imports; shaping is
    # now the lower module. Every import statement in it, at any depth, is checked.
    import ast
    from pathlib import Path

    import controlcore.shaping

    tree = ast.parse(Path(controlcore.shaping.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").lstrip("."))
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    assert not {m for m in imported if m.endswith("references")}, imported
    assert "model" in imported  # sanity: the walk does see its relative imports


def test_reference_kinds_are_the_spec_union() -> None:
    from controlcore.references import REFERENCE_KINDS, reference_schema

    tags = set(reference_schema()["discriminator"]["mapping"])
    assert tags == set(REFERENCE_KINDS)
    assert "constant" not in REFERENCE_KINDS


def test_spec_build_equals_make_reference() -> None:
    from controlcore.references import SineSpec, make_reference

    spec = SineSpec(amplitude=0.3, frequency_hz=0.5, offset=0.1, start=1.0, shaper="zv")
    a, b = spec.build(), make_reference(spec.model_dump())
    for t in (0.5, 1.3, 2.7):
        assert a.evaluate(t) == b.evaluate(t)
    assert a.evaluate(0.5).value == pytest.approx(0.1)  # before start: the offset
