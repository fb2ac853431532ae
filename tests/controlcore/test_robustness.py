"""The family scan (controlcore.robustness): its grid, its plants, its numbers against direct
``margins`` calls and the issue-24 review's figures, and its worst corner in the time domain."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt

from controlcore.controllers import make_controller
from controlcore.experiment import run_experiment
from controlcore.margins import margins
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.robustness import Family, FamilyPlant, family_margins

P = FlexLinkParams.paper()


def _direct(law: str, truth: FlexLinkParams, design: FlexLinkParams, delay_s: float):
    """The issue's repro: the law designed on the 3-mode nominal model, closed on the truth."""
    ctrl = make_controller(law, model=FlexLinkModel(design, 3), dt=1e-3, delay_s=delay_s)
    return margins(FlexLinkModel(truth, 5), ctrl, 1000.0, delay_s)


def test_the_grid_is_nominal_axes_and_corners() -> None:
    plants = Family().plants()
    # Counted by hand: the nominal plant; per loop axis its two points off nominal (payload
    # 50 and 100 g: its nominal is 0 g; the others' centre is nominal), 6 × 2 = 12; all
    # 2⁶ = 64 corners of those axes; the 3 ms delay on the nominal plant. All distinct.
    assert len(plants) == 1 + 12 + 64 + 1
    assert len(set(plants)) == len(plants)
    assert plants[0] == FamilyPlant()
    corner = FamilyPlant(0.1, 3.0, 0.95, 1.1, 0.0, 1024)
    assert corner in plants
    assert FamilyPlant(delay_s=0.003) in plants
    # gauge noise enters no linear loop: no plant of the scan differs by it
    assert {p.gauge_noise_v for p in plants} == {0.0}


def test_a_family_plant_changes_the_nominal_rig_as_named() -> None:
    p = FamilyPlant(0.1, 0.5, 1.05, 0.9, 0.002, 65536).params(P)
    assert p.payload_mass == 0.1
    assert p.damping_ratios == pytest.approx((0.0005, 0.0005, 0.0005), rel=1e-12)
    assert p.youngs_modulus == pytest.approx(68e9 * 1.05, rel=1e-12)
    assert p.hub_inertia == pytest.approx(27.059e-4 * 0.9, rel=1e-12)
    assert p.encoder_counts_per_rev == 65536
    # EI ±5 % moves every clamped-free frequency by √1.05 (ω ∝ √(EI/ρA))
    w_nom = FlexLinkModel(P, 3).clamped_free_omegas
    w_new = FlexLinkModel(P.replace(youngs_modulus=68e9 * 1.05), 3).clamped_free_omegas
    assert np.asarray(w_new) / np.asarray(w_nom) == pytest.approx(math.sqrt(1.05), rel=1e-9)


@pytest.fixture(scope="module")
def pid_scan():
    return family_margins("passivity_pid", n_margins=3)


def test_the_scan_agrees_with_direct_margins_calls(pid_scan) -> None:
    by_plant = {r.plant: r for r in pid_scan.results}
    for plant in (FamilyPlant(), FamilyPlant(payload_mass=0.05), pid_scan.worst.plant):
        direct = _direct("passivity_pid", plant.params(P), plant.design_params(P), plant.delay_s)
        got = by_plant[plant]
        # the same loop built by another path: the same eigenvalues to rounding
        assert got.spectral_radius == pytest.approx(direct.spectral_radius, abs=1e-12)
        if got.margins is not None:
            assert got.margins.delay_margin_s == pytest.approx(direct.delay_margin_s, abs=1e-9)
            assert got.margins.gain_margin == pytest.approx(direct.gain_margin, rel=1e-9)
    # the worst is the largest spectral radius of every plant, and it was fully scanned
    assert pid_scan.worst.spectral_radius == max(r.spectral_radius for r in pid_scan.results)
    assert pid_scan.worst.margins is not None
    assert not pid_scan.stable_everywhere
    d = pid_scan.to_dict()
    assert d["n_plants"] == 78 and d["n_scanned"] == 4  # 3 worst + the nominal plant
    assert d["worst"]["spectral_radius"]["plant"] == pid_scan.worst.plant.to_dict()


def test_the_reviews_figures_for_the_default_laws() -> None:
    """Issue 24's independent review (its own FE reference and closed loop), 4-5 digits."""
    fifty = Family(
        payload_mass=(0.05, 0.05, 0.05),
        damping_scale=(1, 1, 1),
        ei_scale=(1, 1, 1),
        hub_inertia_scale=(1, 1, 1),
        delay_s=(0.001,) * 3,
        encoder_counts_per_rev=(4096,) * 3,
        nominal_delays_s=(),
    )
    for law, rho in (("passivity_pid", 1.0016), ("lqr", 1.0018)):
        scan = family_margins(law, family=fifty, n_margins=0)
        at = next(r for r in scan.results if r.plant.payload_mass == 0.05)
        assert at.spectral_radius == pytest.approx(rho, abs=1e-4)  # the review's 5 digits
    # A 16384-count encoder: strain feedback's delay margin 5.83 → 1.05 ms, gain margin
    # 2.47 → 1.03; the passivity PID goes unstable (ρ = 1.00035).
    fine = FamilyPlant(encoder_counts_per_rev=16384)
    sf = _direct("strain_feedback", fine.params(P), fine.design_params(P), 1e-3)
    assert sf.delay_margin_s == pytest.approx(1.05e-3, abs=0.01e-3)
    assert sf.gain_margin == pytest.approx(1.03, abs=0.01)
    pid = _direct("passivity_pid", fine.params(P), fine.design_params(P), 1e-3)
    assert pid.spectral_radius == pytest.approx(1.00035, abs=1e-5)


def test_the_worst_corner_grows_in_time_as_its_spectral_radius_says(pid_scan) -> None:
    """The real loop (supervisor, quantised encoder) on the worst plant, designed on the
    nominal rig: it grows at ln ρ per period at the pole's frequency until the supervisor
    stops it; the same law on the nominal plant completes."""
    worst = pid_scan.worst
    lam = worst.margins.eigenvalues
    pole = lam[np.argmax(np.abs(lam))]
    growth = math.log(abs(pole)) / 1e-3  # [1/s]
    freq = abs(np.angle(pole)) / (2 * math.pi * 1e-3)  # [Hz]
    assert growth > 1.0 and 20.0 < freq < 200.0  # a beam mode diverging, fast enough to see

    def run(truth: FlexLinkParams, delay_s: float):
        return run_experiment(
            {
                "controller": {"name": "passivity_pid"},
                "reference": {"kind": "step", "amplitude": 0.2},
                "duration_s": 4.0,
                "rig": {
                    "params": truth.to_dict(),
                    "design": "nominal",  # the controller knows only the paper's rig
                    "actuator": {"delay_s": delay_s},
                },
            }
        )

    bad = run(worst.plant.params(P), worst.plant.delay_s)
    assert bad.meta["mode"] == "FAULT", bad.meta["reason"]
    assert "chatter" in bad.meta["reason"] or "diverg" in bad.meta["reason"]
    torque = np.asarray(bad["torque"], dtype=float)
    n = len(torque)
    assert n > 500  # enough samples to fit
    band = sosfiltfilt(butter(4, [20.0, 200.0], btype="band", fs=1000.0, output="sos"), torque)
    block = 100
    rms = np.sqrt([np.mean(band[i : i + block] ** 2) for i in range(0, n - block + 1, block)])
    # the growth, fitted in log over the blocks after the step's transient (from 0.2 s) and
    # before the fault; within 15 %: a 0.1 s block spans 8 periods of a 78 Hz mode, and the
    # zero-phase filter's edge effect costs the last block, which is left out
    k = np.arange(2, len(rms) - 1)
    slope = np.polyfit(k * block * 1e-3, np.log(rms[k]), 1)[0]
    assert slope == pytest.approx(growth, rel=0.15)
    spectrum = np.abs(np.fft.rfft(band[-400:] * np.hanning(400)))
    f_peak = np.fft.rfftfreq(400, 1e-3)[np.argmax(spectrum)]
    assert abs(f_peak - freq) <= 2.5  # the FFT's bin is 2.5 Hz
    good = run(P, 1e-3)
    assert good.meta["mode"] == "IDLE" and good.meta["reason"] == "run complete"


def test_an_encoder_noise_floor_is_the_filter_of_a_coarser_encoder() -> None:
    """``observer_encoder_noise_floor``: the Kalman design takes max(floor, count/√12); 0
    keeps one count/√12. Checked against DelayObserver built with that noise directly."""
    from controlcore.controllers.observer import DelayObserver, ObserverNoise

    fine = FlexLinkModel(P.replace(encoder_counts_per_rev=65536), 3)
    floor = 3e-3
    law = make_controller(
        "strain_feedback", model=fine, dt=1e-3, delay_s=1e-3,
        observer_encoder_noise_floor=floor,
    )  # fmt: skip
    ref = DelayObserver(fine, 1e-3, 1e-3, ObserverNoise(torque_noise=0.005, encoder_noise=floor))
    assert np.array_equal(law._observer.L, ref.L)
    plain = make_controller("strain_feedback", model=fine, dt=1e-3, delay_s=1e-3)
    ref0 = DelayObserver(fine, 1e-3, 1e-3, ObserverNoise(torque_noise=0.005))
    assert np.array_equal(plain._observer.L, ref0.L)  # default: one count/√12, as before
    # a floor below one count of a coarse encoder changes nothing: 1024 counts/√12 = 1.77 mrad
    coarse = FlexLinkModel(P.replace(encoder_counts_per_rev=1024), 3)
    a = make_controller("strain_feedback", model=coarse, dt=1e-3, delay_s=1e-3,
                        observer_encoder_noise_floor=1e-3)  # fmt: skip
    b = make_controller("strain_feedback", model=coarse, dt=1e-3, delay_s=1e-3)
    assert np.array_equal(a._observer.L, b._observer.L)


def test_strain_feedback_with_a_floor_holds_the_family_in_time() -> None:
    """The default strain feedback fails only where the encoder is fine (65536 counts), as
    the issue says; with a 3 mrad floor it is stable on every plant of the family, and its
    worst plant completes a 1.57 rad step in time with 10 mV of gauge noise."""
    plain = family_margins("strain_feedback", n_margins=1)
    bad = [r for r in plain.results if r.spectral_radius >= 1.0]
    assert bad and all(r.plant.encoder_counts_per_rev == 65536 for r in bad)
    floored = family_margins("strain_feedback", {"observer_encoder_noise_floor": 3e-3}, n_margins=1)
    assert floored.stable_everywhere
    worst = floored.worst.plant

    def run(gains: dict, plant: FamilyPlant):
        return run_experiment(
            {
                "controller": {"name": "strain_feedback", "gains": gains},
                "reference": {"kind": "step", "amplitude": 1.57},
                "duration_s": 5.0,
                "rig": {
                    "params": plant.params(P).to_dict(),
                    "design": "nominal",
                    "actuator": {"delay_s": plant.delay_s},
                    "gauge_noise_v": 0.01,
                },
            }
        )

    good = run({"observer_encoder_noise_floor": 3e-3}, worst)
    assert good.meta["mode"] == "IDLE", good.meta["reason"]
    torque = np.asarray(good["torque_requested"], dtype=float)
    late = torque[good.t >= 3.0]
    assert float(np.sqrt(np.mean(late**2))) <= 0.1  # the issue-12 target [N m]
    assert float(np.max(np.abs(torque))) < P.torque_limit  # no saturation
    # the same corner without the floor (its worst plant): unstable, and the loop faults
    failing = run({}, plain.worst.plant)
    assert plain.worst.spectral_radius > 1.0
    assert failing.meta["mode"] == "FAULT", failing.meta["reason"]
