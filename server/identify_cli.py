"""``flexlab identify``: identify the simulated rig offline → JSON and a Bode PNG.

    flexlab identify --out out/identify --payload 0.05 --adopt

Runs ``controlcore.identification.identify`` (the safe multisine under a weak hub PD, on the
loop engine in virtual time), writes ``identify.json`` (FRF, modes with 95 % intervals, the
comparison with the design model; with ``--adopt`` the fitted rig parameters and the default
laws' margins before and after) and ``identify.png`` (Bode with coherence and the fit).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> None:
    p = sub.add_parser("identify", help="identify the simulated rig: FRF, modes ± 95 %%, Bode PNG")
    p.add_argument("--out", default="out/identify", help="output directory")
    p.add_argument("--seed", type=int, default=1, help="noise seed of the sim rig")
    p.add_argument("--periods", type=int, default=6, help="periods (the first is discarded)")
    p.add_argument("--period-s", type=float, default=10.0, help="multisine period [s]")
    p.add_argument("--amplitude", type=float, default=0.2, help="peak torque [N m] (<= 1)")
    p.add_argument("--payload", type=float, default=0.0, help="tip payload of the rig [kg]")
    p.add_argument("--gauge-noise-v", type=float, default=0.005, help="[V] rms per gauge")
    p.add_argument("--adopt", action="store_true", help="fit the rig and redesign the laws")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    # Imported here, as server.cli does: `flexlab --help` should not load scipy.
    from tqdm import tqdm

    from controlcore.analysis import json_ready
    from controlcore.identification import ExcitationConfig, IdentificationError, identify
    from controlcore.identification.adopt import DEFAULT_LAWS, fit_params, redesign
    from controlcore.model import FlexLinkModel
    from controlcore.params import FlexLinkParams
    from controlcore.simrig import SimRigConfig

    from .identify_plot import write_bode

    try:
        cfg = ExcitationConfig(
            periods=args.periods, period_s=args.period_s, torque_amplitude_nm=args.amplitude
        )
        nominal = FlexLinkParams.paper()
        truth = nominal.replace(payload_mass=args.payload)
        rig = SimRigConfig(params=truth, gauge_noise_v=args.gauge_noise_v)
    except ValueError as exc:
        print(f"flexlab identify: {exc}", file=sys.stderr)
        return 2
    bar = tqdm(total=100, desc="identify", unit="%", disable=args.quiet, file=sys.stderr)

    def progress(f: float) -> None:
        bar.n = int(100 * f)
        bar.refresh()

    try:
        ident = identify(cfg, rig, seed=args.seed, design=FlexLinkModel(nominal, 3),
                         progress=progress)  # fmt: skip
    except IdentificationError as exc:
        bar.close()
        print(f"flexlab identify: {exc}", file=sys.stderr)
        return 1
    bar.close()
    result = ident.to_dict()
    if args.adopt:
        adopted = fit_params(ident.fit, nominal)
        plant = FlexLinkModel(truth, rig.n_modes)
        delay = float(rig.actuator.delay_s)
        result["adopt"] = {
            "adopted": adopted.to_dict(),
            "margins_before": redesign(nominal, plant, laws=DEFAULT_LAWS, delay_s=delay),
            "margins_after": redesign(adopted.params, plant, laws=DEFAULT_LAWS, delay_s=delay),
        }
    result = json_ready(result)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "identify.json").write_text(json.dumps(result, indent=1))
    write_bode(result, out / "identify.png")
    summary = {
        "modes": [
            {k: m[k] for k in ("frequency_hz", "frequency_pm95_hz", "zeta", "zeta_pm95")}
            for m in result["fit"]["modes"]
        ],
        "comparison": [
            {k: r[k] for k in ("mode", "omega_identified", "omega_design", "design_in_ci95")}
            for r in result["comparison"]
        ],
    }
    if args.adopt:
        summary["adopted"] = result["adopt"]["adopted"]["fitted"]
    print(json.dumps(summary, indent=2))
    print(f"wrote {out / 'identify.json'} and {out / 'identify.png'}", file=sys.stderr)
    return 0
