"""``flexlab``: the command line of FlexLink Lab.

    flexlab serve       start the console (sim rig by default) on http://127.0.0.1:8000
    flexlab simulate    one experiment offline (a preset or a JSON spec) → metrics, CSV, PNG
    flexlab reproduce   rerun the paper's Figs. 7–11 on the simulated rig
    flexlab emulator    the serial device emulator on a pseudo-terminal
    flexlab export      a recorded run → CSV

Exit codes: 0 success, 1 the experiment ran but failed its purpose (e.g. a FAULT), 2 bad
usage or input, 3 a runtime failure (port busy, device missing).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "SIM_PRESETS"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_RUNTIME = 0, 1, 2, 3

#: Offline experiments `flexlab simulate --preset NAME` knows, with SI gains (PHYSICS.md §5–6).
SIM_PRESETS: dict[str, dict[str, Any]] = {
    "strain_feedback_step": {
        "controller": {"name": "strain_feedback", "gains": {"kp": 3.0, "kv": 1.2, "g": 1.0}},
        "reference": {"kind": "step", "amplitude": 1.57},
        "duration_s": 3.0,
    },
    "joint_pd_step": {
        "controller": {"name": "joint_pd", "gains": {}},
        "reference": {"kind": "step", "amplitude": 1.57},
        "duration_s": 3.0,
    },
    "passivity_pid_step": {
        "controller": {"name": "passivity_pid", "gains": {}},
        "reference": {"kind": "step", "amplitude": 1.57},
        "duration_s": 4.0,
    },
    "passivity_pid_sine": {
        "controller": {"name": "passivity_pid", "gains": {}},
        "reference": {"kind": "sine", "amplitude": 0.2617, "frequency_hz": 0.318},
        "duration_s": 10.0,
    },
    "lqr_step": {
        "controller": {"name": "lqr", "gains": {}},
        "reference": {"kind": "step", "amplitude": 1.57},
        "duration_s": 3.0,
    },
}


def _die(message: str, code: int = EXIT_USAGE) -> int:
    print(f"flexlab: error: {message}", file=sys.stderr)
    return code


# --- serve -------------------------------------------------------------------------------
def _cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from server.config import Settings

    # Only the flags given: everything else comes from FLEXLAB_* or the Settings defaults.
    given = {
        "host": args.host,
        "port": args.port,
        "backend": args.backend,
        "data_dir": args.data_dir,
        "lecturer_token": args.lecturer_token,
        "backend_options": {"port": args.device} if args.device else None,
        "viser": False if args.no_viser else None,
    }
    try:
        settings = Settings(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "settings"
        message = str(first["msg"]).removeprefix("Value error, ")
        return _die(f"{field}: {message}")
    from server.main import run_server

    try:
        run_server(settings)
    except OSError as exc:
        return _die(str(exc), EXIT_RUNTIME)
    return EXIT_OK


# --- simulate ----------------------------------------------------------------------------
def _load_spec(args: argparse.Namespace) -> dict[str, Any]:
    if args.spec:
        text = Path(args.spec).read_text() if args.spec != "-" else sys.stdin.read()
        spec = json.loads(text)
        if not isinstance(spec, dict):
            raise ValueError("the experiment spec must be a JSON object")
        return spec
    return json.loads(json.dumps(SIM_PRESETS[args.preset]))


def run_experiment(spec: dict[str, Any], *, progress: bool = False) -> dict[str, Any]:
    """Run an experiment spec in virtual time on the sim rig, through the real control loop.

    Spec keys: controller {name, gains}, reference {kind, ...}, duration_s, and optionally
    rate_hz, n_modes (plant), params (FlexLinkParams fields), actuator (backlash_rad, ...),
    gauge_noise_v, seed. Returns {"samples": ndarray, "fields": names, "status": dict}.
    """
    from controlcore.loop import ControlLoop
    from controlcore.params import FlexLinkParams
    from hw.sim import ActuatorOptions, SimRig

    known = {"controller", "reference", "duration_s", "rate_hz", "n_modes", "params", "actuator",
             "gauge_noise_v", "seed", "name", "description"}  # fmt: skip
    unknown = set(spec) - known
    if unknown:
        raise ValueError(f"unknown experiment field(s): {', '.join(sorted(unknown))}")
    duration = float(spec.get("duration_s", 3.0))
    if not (math.isfinite(duration) and 0 < duration <= 600):
        raise ValueError("duration_s must be in (0, 600] s")
    rate = float(spec.get("rate_hz", 1000.0))
    params = FlexLinkParams.from_dict(spec.get("params", {}))
    rig = SimRig(
        params,
        int(spec.get("n_modes", 5)),
        dt=1.0 / rate,
        clock="virtual",
        actuator=ActuatorOptions(**spec.get("actuator", {})),
        gauge_noise_v=float(spec.get("gauge_noise_v", 0.0)),
        seed=spec.get("seed", 0),
    )
    ring_s = duration + 2.0
    ctrl = spec.get("controller", {"name": "joint_pd", "gains": {}})
    loop = ControlLoop(rig, rate_hz=rate, virtual_time=True, ring_seconds=ring_s)
    loop.set_controller(ctrl["name"], ctrl.get("gains", {}))
    loop.set_reference(spec.get("reference", {"kind": "step", "amplitude": 0.0}))
    loop.run(duration_s=duration)
    chunk = 0.1
    steps = int(math.ceil(duration / chunk))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc="simulating", unit="x0.1 s", leave=False, file=sys.stderr)
    for _ in range(steps):
        loop.run_for(chunk)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    loop.run_for(2 * loop.dt)  # the cycle that sees the duration elapse ends the run
    status = loop.status()
    run = status["run"]
    rows, _ = loop.ring.read_since(run["start_seq"])
    end = run["end_seq"] if run["end_seq"] is not None else loop.ring.seq
    rows = rows[: end - run["start_seq"]]
    loop.shutdown()
    return {"samples": rows, "fields": loop.layout.names, "status": status}


def _metrics(result: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any]:
    import numpy as np

    rows, names = result["samples"], result["fields"]
    col = {n: rows[:, i] for i, n in enumerate(names)}
    out: dict[str, Any] = {
        "mode_at_end": result["status"]["mode"],
        "reason": result["status"]["reason"],
        "samples": int(rows.shape[0]),
        "peak_torque_nm": float(np.abs(col["torque"]).max()) if rows.size else 0.0,
        "peak_tip_deflection_m": float(np.abs(col["tip_deflection"]).max()) if rows.size else 0.0,
    }
    try:
        from controlcore import analysis

        t = col["t"] - col["t"][0]
        kind = spec.get("reference", {}).get("kind")
        if kind == "step":
            m = analysis.step_metrics(
                t, col["tip_angle"], float(spec["reference"]["amplitude"]),
                torque=col["torque"], tip_deflection=col["tip_deflection"],
            )  # fmt: skip
            out["step"] = m.to_dict()
        elif kind in ("sine", "square", "chirp"):
            out["tracking"] = analysis.tracking_error(
                t, col["tip_angle"], col["reference"]
            ).to_dict()
    except Exception as exc:  # noqa: BLE001 - metrics are a bonus, the data are written anyway
        out["metrics_error"] = f"{type(exc).__name__}: {exc}"
    return out


def _write_outputs(result: dict[str, Any], metrics: dict[str, Any], out: Path, stem: str) -> None:
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    rows, names = result["samples"], result["fields"]
    np.savetxt(out / f"{stem}.csv", rows, delimiter=",", header=",".join(names), comments="")
    (out / f"{stem}.json").write_text(json.dumps(metrics, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    col = {n: rows[:, i] for i, n in enumerate(names)}
    t = col["t"] - col["t"][0] if rows.size else col["t"]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(t, col["reference"], "b-", label="reference")
    axes[0].plot(t, col["tip_angle"], "r-", label="tip angle (estimate)")
    axes[0].plot(t, col["hub_angle"], "k:", label="hub angle")
    axes[0].set_ylabel("rad")
    axes[0].legend(loc="best")
    axes[1].plot(t, 1e3 * col["tip_deflection"], "g-")
    axes[1].set_ylabel("tip deflection [mm]")
    axes[2].plot(t, col["torque"], "m-")
    axes[2].set_ylabel("torque [N m]")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.suptitle(stem)
    fig.tight_layout()
    fig.savefig(out / f"{stem}.png", dpi=110)
    plt.close(fig)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from controlcore.loop import LoopCommandError

    try:
        spec = _load_spec(args)
        result = run_experiment(spec, progress=not args.quiet)
    except (ValueError, TypeError, KeyError, LoopCommandError, OSError) as exc:
        return _die(str(exc))
    metrics = _metrics(result, spec)
    stem = args.name or args.preset or Path(args.spec).stem
    _write_outputs(result, metrics, Path(args.out), stem)
    print(json.dumps(metrics, indent=2))
    print(f"wrote {Path(args.out) / stem}.{{csv,json,png}}", file=sys.stderr)
    return EXIT_OK if metrics["mode_at_end"] == "IDLE" else EXIT_FAILED


# --- reproduce ---------------------------------------------------------------------------
def _cmd_reproduce(args: argparse.Namespace) -> int:
    try:
        from controlcore.experiments import PRESETS, run_preset
    except ImportError as exc:
        return _die(f"paper presets unavailable: {exc}", EXIT_RUNTIME)
    names = args.only or list(PRESETS)
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        return _die(f"unknown preset(s) {unknown}; choose from {sorted(PRESETS)}")
    from tqdm import tqdm

    out = Path(args.out)
    summary = {}
    for name in tqdm(names, desc="paper figures", unit="fig", disable=args.quiet, file=sys.stderr):
        summary[name] = run_preset(name, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print(json.dumps(summary, indent=2, default=float))
    return EXIT_OK


# --- emulator ----------------------------------------------------------------------------
def _cmd_emulator(args: argparse.Namespace, rest: list[str]) -> int:
    try:
        from hw.emulator import main as emulator_main
    except ImportError as exc:
        return _die(f"emulator unavailable: {exc}", EXIT_RUNTIME)
    return int(emulator_main(rest) or 0)


# --- export ------------------------------------------------------------------------------
def _cmd_export(args: argparse.Namespace) -> int:
    names = [str(args.run_id)]
    if str(args.run_id).isdigit():
        names.insert(0, f"run-{int(args.run_id):06d}")  # the recorder's folder naming
    candidates = [Path(args.data_dir) / n / "samples.csv" for n in names]
    source = next((p for p in candidates if p.exists()), None)
    if source is None:
        return _die(f"no recorded run {args.run_id!r} under {args.data_dir}", EXIT_USAGE)
    data = source.read_bytes()
    if args.out == "-":
        sys.stdout.buffer.write(data)
    else:
        Path(args.out).write_bytes(data)
        print(f"wrote {args.out} ({len(data)} bytes)", file=sys.stderr)
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flexlab", description="FlexLink Lab: a web lab console for a flexible robot arm."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="start the console server (sim rig by default)")
    # No defaults here: server.config.Settings holds them (and reads FLEXLAB_*).
    p.add_argument("--host", help="bind address (FLEXLAB_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (FLEXLAB_PORT, default 8000)")
    p.add_argument("--backend", help="rig backend: sim or serial (FLEXLAB_BACKEND, default sim)")
    p.add_argument("--device", help="serial port of the DAQ (with --backend serial)")
    p.add_argument(
        "--data-dir", help="where runs are recorded (FLEXLAB_DATA_DIR, default data/runs)"
    )
    p.add_argument("--lecturer-token", help="token that can revoke leases (needed off loopback)")
    p.add_argument("--no-viser", action="store_true", help="do not start the 3D view")

    p = sub.add_parser("simulate", help="run one experiment offline → metrics, CSV, PNG")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--preset", choices=sorted(SIM_PRESETS), help="a built-in experiment")
    g.add_argument("--spec", help="a JSON experiment spec file ('-' for stdin)")
    p.add_argument("--out", default="out", help="output directory (default ./out)")
    p.add_argument("--name", help="file stem of the outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = sub.add_parser("reproduce", help="rerun the paper's figures on the simulated rig")
    p.add_argument("--out", default="out/paper", help="output directory (default ./out/paper)")
    p.add_argument("--only", nargs="*", help="just these presets")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    sub.add_parser("emulator", help="the serial device emulator (see `flexlab emulator --help`)",
                   add_help=False)  # fmt: skip

    p = sub.add_parser("export", help="a recorded run to CSV")
    p.add_argument("run_id", help="run id (as listed by GET /api/runs)")
    p.add_argument("--data-dir", default="data/runs", help="the server's data directory")
    p.add_argument("--out", default="-", help="output file ('-' for stdout)")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "emulator":
        return _cmd_emulator(argparse.Namespace(), argv[1:])
    args = build_parser().parse_args(argv)
    handlers = {
        "serve": _cmd_serve,
        "simulate": _cmd_simulate,
        "reproduce": _cmd_reproduce,
        "export": _cmd_export,
    }
    return handlers[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
