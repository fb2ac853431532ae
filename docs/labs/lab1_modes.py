"""Lab 1 — the beam's modes from an FFT, and the hub inertia they imply.

The hub is held by a stiff position servo (joint PD, kp = 25 N·m/rad, kd = 0.05 N·m·s/rad), a
0.2 rad step rings the beam, and the strain and encoder records are Fourier-analysed. The
servo-held frequencies are not the hub-free ones the console's Model panel lists: fitting the
servo-held model to the peaks identifies the hub inertia and the servo stiffness.

    .venv/bin/python docs/labs/lab1_modes.py fft [--hub-inertia 0.0125] [--duration 10]  # Q1, Q3
    .venv/bin/python docs/labs/lab1_modes.py fit [--peaks 1.98 8.6 19.07]              # Q2
    .venv/bin/python docs/labs/lab1_modes.py model [--hub-inertia 0.0125] [--url URL]  # Q3
    .venv/bin/python docs/labs/lab1_modes.py csv run-000001.csv [--column strain_0]    # console

``fft`` runs the console's experiment through ``run_experiment`` (the real loop, the default
rig's 1 ms delay); ``model --url`` changes a running server's sim rig with ``PUT /api/model``
(it takes the lease as "lab1") and reads back ``GET /api/model``.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np
from labkit import change_rig, show, step_spec

from controlcore.analysis import amplitude_spectrum, find_peaks
from controlcore.experiment import run_experiment
from controlcore.identification import fit_servo_rig, servo_frequencies_hz
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams

PAPER_PEAKS_HZ = (1.98, 8.6, 19.07)  # the paper's Fig. 8 FFT, hub on a servo
SERVO_KD = 0.05  # [N m s/rad]: a light damping so the peaks stay sharp


def uniform(t: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """``x`` resampled on a uniform grid of ``dt`` [s]: an FFT assumes equal spacing, and a
    recorded run can miss samples (compare ``np.diff(t)`` with the period)."""
    grid = np.arange(t[0], t[-1], dt)
    return np.interp(grid, t, x)


def hub_free_hz(hub_inertia: float | None, n_modes: int = 5) -> list[float]:
    """The first three system (hub free) frequencies [Hz]: the Model panel's 'system' column."""
    params = FlexLinkParams.paper()
    if hub_inertia is not None:
        params = params.replace(hub_inertia=hub_inertia)
    return [float(w) / (2 * math.pi) for w in FlexLinkModel(params, n_modes).system_omegas[:3]]


def fft(
    hub_inertia: float | None, stiffness: float, duration_s: float, n_peaks: int = 4
) -> dict[str, Any]:
    """Q1/Q3: the console's servo experiment, its FFT peaks, and the model's prediction."""
    spec = step_spec(
        "joint_pd", {"kp": stiffness, "kd": SERVO_KD}, amplitude_rad=0.2, duration_s=duration_s
    )
    if hub_inertia is not None:
        spec["rig"]["params"] = {"hub_inertia": hub_inertia}  # as PUT /api/model does
    result = run_experiment(spec)
    dt = 1e-3
    peaks = {}
    for signal in ("strain_0", "hub_angle"):
        x = uniform(result.t, result[signal], dt)
        spectrum = amplitude_spectrum(x, dt, pad=4)
        found = find_peaks(spectrum, n_peaks, min_hz=0.5, min_separation_hz=1.0)
        peaks[signal] = [round(p.frequency_hz, 3) for p in found]
    params = FlexLinkParams.paper()
    if hub_inertia is not None:
        params = params.replace(hub_inertia=hub_inertia)
    predicted = servo_frequencies_hz(params, stiffness, SERVO_KD, 5)[:n_peaks]
    return {
        "hub_inertia_kg_m2": params.hub_inertia,
        "servo_kp_nm_per_rad": stiffness,
        "mode_at_end": result.meta["mode"],
        "record_s": float(result.t[-1] - result.t[0]),
        "fft_peaks_hz": peaks,
        "servo_model_hz": [round(float(f), 3) for f in predicted],
        "hub_free_hz": [round(f, 3) for f in hub_free_hz(hub_inertia)],
    }


def read_csv(path: str, column: str) -> tuple[np.ndarray, np.ndarray]:
    """``t`` and one column of a recorded run's CSV (header cells ``name [unit]``)."""
    with open(path, encoding="utf-8") as fh:
        header = [cell.split(" [")[0].strip() for cell in fh.readline().strip().split(",")]
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return data[:, header.index("t")], data[:, header.index(column)]


def csv_peaks(path: str, column: str) -> dict[str, Any]:
    """The console's CSV: FFT peaks after resampling on ``t``, and the naive FFT's (rows taken
    as 1 ms apart), which a run with missing samples stretches."""
    t, x = read_csv(path, column)
    dt = 1e-3
    gaps = int(np.count_nonzero(np.diff(t) > 1.5 * dt))

    def peaks_of(samples: np.ndarray) -> list[float]:
        spectrum = amplitude_spectrum(samples, dt, pad=4)
        found = find_peaks(spectrum, 3, min_hz=0.5, min_separation_hz=1.0)
        return [round(p.frequency_hz, 3) for p in found]

    return {
        "rows": int(t.size),
        "record_s": float(t[-1] - t[0]),
        "gaps": gaps,
        "peaks_hz": peaks_of(uniform(t, x, dt)),
        "naive_peaks_hz": peaks_of(x),
    }


def fit(peaks_hz: list[float]) -> dict[str, Any]:
    """Q2: fit (I_h, k) of the servo-held model to measured peaks."""
    out = fit_servo_rig(peaks_hz, n_modes=5).to_dict()
    err = np.abs(np.asarray(out["predicted_hz"]) / np.asarray(out["measured_hz"]) - 1.0)
    out["relative_error_per_peak"] = [round(float(e), 4) for e in err]
    return out


def model(hub_inertia: float, url: str | None) -> dict[str, Any]:
    """Q3: the hub-free frequencies before and after setting I_h (offline, or on a server)."""
    if not url:
        return {
            "source": "FlexLinkModel (5 modes, as the sim rig)",
            "before_hz": [round(f, 3) for f in hub_free_hz(None)],
            "after_hz": [round(f, 3) for f in hub_free_hz(hub_inertia)],
        }

    def system_hz(m: dict[str, Any]) -> list[float]:
        plant = m.get("plant") or {}  # the sim rig's summary
        return [round(w / (2 * math.pi), 3) for w in plant.get("system_omegas_rad_s", [])[:3]]

    changed = change_rig(url, "lab1", hub_inertia=hub_inertia)
    before, after = system_hz(changed["before"]), system_hz(changed["after"])
    return {"source": url + "/api/model", "before_hz": before, "after_hz": after}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fft", help="Q1/Q3: servo-held step, FFT peaks")
    f.add_argument("--hub-inertia", type=float, default=None, help="[kg m^2] (default: Table 1)")
    f.add_argument("--stiffness", type=float, default=25.0, help="servo kp [N m/rad]")
    f.add_argument("--duration", type=float, default=10.0, help="[s] (resolution 1/duration)")
    f.add_argument("--peaks", type=int, default=4, help="how many of the largest peaks")
    g = sub.add_parser("fit", help="Q2: fit I_h and k to peaks")
    g.add_argument("--peaks", type=float, nargs="+", default=list(PAPER_PEAKS_HZ))
    m = sub.add_parser("model", help="Q3: hub-free frequencies before/after setting I_h")
    m.add_argument("--hub-inertia", type=float, default=0.0125, help="[kg m^2]")
    m.add_argument("--url", default=None, help="a running server (default: offline)")
    c = sub.add_parser("csv", help="FFT peaks of a recorded run's CSV (resampled on t)")
    c.add_argument("path")
    c.add_argument("--column", default="strain_0")
    args = ap.parse_args(argv)
    if args.command == "csv":
        report = csv_peaks(args.path, args.column)
    elif args.command == "fft":
        report = fft(args.hub_inertia, args.stiffness, args.duration, args.peaks)
    elif args.command == "fit":
        report = fit(args.peaks)
    else:
        report = model(args.hub_inertia, args.url)
    show(report)
    return report


if __name__ == "__main__":
    main()
