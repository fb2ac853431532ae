"""Lab 1 — identify the modes from an FFT, and fit the rig preset to it.

The hub is held by a position servo (joint PD, kp = 25 N·m/rad), the beam is kicked, and the
encoder and a strain gauge ring at the servo-held frequencies. The FFT's peaks are fitted with
the model to estimate the hub inertia and the servo stiffness (PHYSICS.md §4).

    .venv/bin/python docs/labs/lab1_modes.py            # offline, on the simulated rig
    .venv/bin/python docs/labs/lab1_modes.py --quick    # 8 s record instead of 20 s
"""

from __future__ import annotations

import argparse
import json

from controlcore.analysis import amplitude_spectrum, find_peaks
from controlcore.identification import fit_servo_rig
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.simulate import simulate


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a shorter record")
    ap.add_argument("--stiffness", type=float, default=25.0, help="servo kp [N m/rad]")
    args = ap.parse_args(argv)
    duration = 8.0 if args.quick else 20.0
    # The "unknown" rig: the motor rotor adds to the hub inertia (the paper's rig did).
    rig = FlexLinkModel(FlexLinkParams(hub_inertia=0.0125), n_modes=6)
    kp, kd = args.stiffness, 0.05

    def servo_with_kick(t, m):
        return -kp * m.hub_angle - kd * m.hub_rate + (4.0 if t < 0.02 else 0.0)

    res = simulate(rig, servo_with_kick, None, duration)
    spectrum = amplitude_spectrum(res.measured_angle, 1e-3, pad=4)
    peaks = find_peaks(spectrum, 3, min_hz=0.5, min_separation_hz=1.0)
    measured = [round(p.frequency_hz, 3) for p in peaks]
    fit = fit_servo_rig(measured, damping=kd, n_modes=6)
    hub_free = FlexLinkModel(fit.params(), 5).system_omegas[:3] / (2 * 3.141592653589793)
    report = {
        "fft_peaks_hz": measured,
        "fit": fit.to_dict(),
        "identified_rig_hub_free_hz": [round(f, 3) for f in hub_free],
        "question": "Why are these not the paper's 9.37/21.90/47.28 Hz? (hint: the servo)",
    }
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
