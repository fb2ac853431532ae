"""``flexlab``: the command line of FlexLink Lab.

    flexlab serve       start the console (sim rig by default) on http://127.0.0.1:8000
    flexlab edge        a read-only web tier for a rig's audience, fed by its NATS bus
    flexlab simulate    one experiment offline (a preset or a JSON spec) → metrics, CSV, PNG
    flexlab reproduce   rerun the paper's Figs. 7–11 on the simulated rig
    flexlab identify    identify the simulated rig: FRF, modes ± 95 %, Bode PNG
    flexlab emulator    the serial device emulator on a pseudo-terminal
    flexlab export      a recorded run → CSV, MCAP or MAT
    flexlab plot        recorded runs → PNG
    flexlab map         a gain map offline (stability + metrics over two gains) → PNG, CSV

Exit codes: 0 success, 1 the experiment ran but failed its purpose (e.g. a FAULT), 2 bad
usage or input, 3 a runtime failure (port busy, device missing).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["main", "SIM_PRESET_NAMES", "load_spec"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_RUNTIME = 0, 1, 2, 3

#: Offline experiments ``flexlab simulate --preset NAME`` knows: the experiments behind the
#: paper presets (``controlcore.experiments.SPECS``), as ExperimentSpec JSON.
SIM_PRESET_NAMES = (
    "strain_feedback_step", "joint_pd_step", "passivity_pid_step", "passivity_pid_sine",
    "lqr_step",
)  # fmt: skip


def _sim_presets() -> dict[str, dict[str, Any]]:
    from controlcore.experiments import SPECS

    return {n: SPECS[n].model_dump(mode="json") for n in SIM_PRESET_NAMES if n in SPECS}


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
def load_spec(args: argparse.Namespace) -> Any:
    """The ExperimentSpec of ``--preset`` or of ``--spec`` (a ``POST /api/simulate`` body).

    Raises LabError (422 naming the field) or ValueError for a refused spec.
    """
    from controlcore.experiment import ExperimentSpec
    from controlcore.simrig import SimRigConfig
    from server.schemas import SimulateRequest
    from server.simulation import experiment_spec

    if not args.spec:
        return ExperimentSpec.model_validate(_sim_presets()[args.preset])
    text = Path(args.spec).read_text() if args.spec != "-" else sys.stdin.read()
    body = json.loads(text)
    if not isinstance(body, dict):
        raise ValueError("the experiment spec must be a JSON object (a POST /api/simulate body)")
    request = SimulateRequest.model_validate(body).model_dump(exclude_none=True, mode="json")
    # As the server does for a request: the paper rig (the server's default live rig), and
    # the controller and reference the server starts with when the spec leaves them out.
    return experiment_spec(
        request,
        rig=SimRigConfig(),
        controller={"name": "joint_pd", "gains": {}},
        reference={"kind": "step", "amplitude": 0.0},
        rate_hz=1000.0,
    )


def _write_outputs(result: Any, summary: dict[str, Any], out: Path, stem: str) -> None:
    """``<stem>.csv`` (header ``name [unit]``, t from 0), ``.json`` (the summary), ``.png``."""
    import numpy as np

    from server.plots import step_figure

    out.mkdir(parents=True, exist_ok=True)
    names = ["t", *result.names]
    units = ["s", *(result.info[n].unit for n in result.names)]
    data = np.column_stack([result[n] for n in names]) if len(result) else np.empty((0, 1))
    header = ",".join(f"{n} [{u}]" for n, u in zip(names, units, strict=True))
    np.savetxt(out / f"{stem}.csv", data, delimiter=",", header=header, comments="", fmt="%r")
    (out / f"{stem}.json").write_text(json.dumps(summary, indent=2) + "\n")
    if len(result) and "true_tip_angle" in result:
        step_figure(result, stem).savefig(out / f"{stem}.png", dpi=110)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from controlcore.experiment import run_experiment
    from controlcore.loop import LoopCommandError
    from server.errors import LabError

    try:
        spec = load_spec(args)
    except LabError as exc:
        return _die(exc.message)
    except ValidationError as exc:
        from server.errors import field_of
        from server.schemas import union_tags

        first = exc.errors()[0]
        return _die(f"{field_of(first, frozenset(union_tags()))}: {first['msg']}")
    except (ValueError, OSError) as exc:
        return _die(str(exc))
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(
            total=spec.duration_s,
            desc="simulating",
            leave=False,
            file=sys.stderr,
            bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s of virtual time",
        )
    try:
        result = run_experiment(
            spec, progress=(lambda f: bar.update(f * spec.duration_s - bar.n)) if bar else None
        )
    except LoopCommandError as exc:
        return _die(exc.message)
    except ValueError as exc:
        return _die(str(exc))
    finally:
        if bar is not None:
            bar.close()
    summary = {
        "mode_at_end": result.meta.get("mode"),
        "reason": result.meta.get("reason"),
        "metrics": result.metrics,
    }
    stem = args.name or args.preset or Path(args.spec).stem
    _write_outputs(result, summary, Path(args.out), stem)
    print(json.dumps(summary, indent=2))
    print(f"wrote {Path(args.out) / stem}.{{csv,json,png}}", file=sys.stderr)
    return EXIT_OK if summary["mode_at_end"] == "IDLE" else EXIT_FAILED


# --- reproduce ---------------------------------------------------------------------------
def _cmd_reproduce(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from controlcore.experiments import PRESETS
    from server.plots import reproduce_preset

    names = args.only or list(PRESETS)
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        return _die(f"unknown preset(s) {unknown}; choose from {sorted(PRESETS)}")
    out = Path(args.out)
    summary = {}
    for name in tqdm(names, desc="paper figures", unit="fig", disable=args.quiet, file=sys.stderr):
        summary[name] = reproduce_preset(name, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print(json.dumps(summary, indent=2, default=float))
    return EXIT_OK


# --- identify ----------------------------------------------------------------------------
def _cmd_identify(args: argparse.Namespace) -> int:
    from server.identify_cli import run

    return run(args)


# --- emulator ----------------------------------------------------------------------------
def _cmd_map(args: argparse.Namespace) -> int:
    from server.maps_cli import run

    return run(args)


def _cmd_emulator(args: argparse.Namespace, rest: list[str]) -> int:
    from hw.emulator import main as emulator_main

    return int(emulator_main(rest) or 0)


# --- export and plot ---------------------------------------------------------------------
def _data_dir(given: str | None) -> str:
    """``--data-dir`` if given, else the server's own setting (FLEXLAB_DATA_DIR or its
    default), so export and plot find the runs the server recorded."""
    if given:
        return given
    from server.config import Settings

    return str(Settings().data_dir)


def _run_dirs(data_dir: str | None, run_ids: list[str]) -> list[Path]:
    from server.recorder import RunNotFound
    from server.run_data import run_dir

    data_dir = _data_dir(data_dir)
    out = []
    for rid in run_ids:
        if not rid.isdigit():
            raise ValueError(f"run id {rid!r} is not a number (as listed by GET /api/runs)")
        try:
            out.append(run_dir(Path(data_dir), int(rid)))
        except RunNotFound:
            raise ValueError(f"no recorded run {rid} under {data_dir}") from None
    return out


def _cmd_export(args: argparse.Namespace) -> int:
    from server.exports import write_export

    try:
        (source,) = _run_dirs(args.data_dir, [str(args.run_id)])
    except ValueError as exc:
        return _die(str(exc))
    if args.out == "-":
        if args.format != "csv":
            return _die("--out - (stdout) is for --format csv; name a file for mcap or mat")
        sys.stdout.buffer.write((source / "samples.csv").read_bytes())
        return EXIT_OK
    written = write_export(source, args.format, Path(args.out))
    for path in written:
        print(f"wrote {path} ({path.stat().st_size} bytes)", file=sys.stderr)
    return EXIT_OK


def _cmd_plot(args: argparse.Namespace) -> int:
    from server.plots import write_plot

    try:
        dirs = _run_dirs(args.data_dir, [str(r) for r in args.run_ids])
    except ValueError as exc:
        return _die(str(exc))
    path = write_plot(dirs, Path(args.out), align=args.align)
    print(f"wrote {path}", file=sys.stderr)
    return EXIT_OK


def _cmd_edge(args: argparse.Namespace) -> int:
    import uvicorn

    from server.edge import create_edge_app

    app = create_edge_app(args.rig, scene=not args.no_viser, viser_port=args.viser_port)
    try:
        uvicorn.run(app, host=args.host, port=args.port, log_level="warning",
                    ws_per_message_deflate=False)  # fmt: skip
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        return _die(f"the edge did not start: {exc}", EXIT_RUNTIME)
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

    p = sub.add_parser("edge", help="a read-only web tier fed by a rig's NATS bus")
    p.add_argument("--rig", required=True, help="the rig server's URL, e.g. http://rig:8000")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8100, help="HTTP port (default 8100)")
    p.add_argument("--viser-port", type=int, default=0, help="its 3D scene's port (0: any)")
    p.add_argument("--no-viser", action="store_true", help="no 3D scene at this edge")

    p = sub.add_parser("simulate", help="run one experiment offline → metrics, CSV, PNG")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--preset", choices=sorted(SIM_PRESET_NAMES), help="a built-in experiment")
    g.add_argument("--spec", help="a JSON file with a POST /api/simulate body ('-' for stdin)")
    p.add_argument("--out", default="out", help="output directory (default ./out)")
    p.add_argument("--name", help="file stem of the outputs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    p = sub.add_parser("reproduce", help="rerun the paper's figures on the simulated rig")
    p.add_argument("--out", default="out/paper", help="output directory (default ./out/paper)")
    p.add_argument("--only", nargs="*", help="just these presets")
    p.add_argument("--quiet", action="store_true", help="no progress bar")

    from server.identify_cli import add_parser as add_identify_parser

    add_identify_parser(sub)

    from server.maps_cli import add_parser as add_map_parser

    add_map_parser(sub)

    sub.add_parser("emulator", help="the serial device emulator (see `flexlab emulator --help`)",
                   add_help=False)  # fmt: skip

    p = sub.add_parser("export", help="a recorded run to CSV, MCAP or MAT")
    p.add_argument("run_id", help="run id (as listed by GET /api/runs)")
    p.add_argument("--format", choices=["csv", "mcap", "mat"], default="csv")
    p.add_argument(
        "--data-dir", help="the server's data directory (FLEXLAB_DATA_DIR, default data/runs)"
    )
    p.add_argument("--out", default="-", help="output file ('-' for stdout, csv only)")

    p = sub.add_parser("plot", help="a recorded run's figure (several: overlaid) as PNG")
    p.add_argument("run_ids", nargs="+", help="run ids (as listed by GET /api/runs)")
    p.add_argument("--align", choices=["start", "step"], default="start")
    p.add_argument(
        "--data-dir", help="the server's data directory (FLEXLAB_DATA_DIR, default data/runs)"
    )
    p.add_argument("--out", default="runs.png", help="output PNG")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "emulator":
        return _cmd_emulator(argparse.Namespace(), argv[1:])
    args = build_parser().parse_args(argv)
    handlers = {
        "serve": _cmd_serve,
        "edge": _cmd_edge,
        "simulate": _cmd_simulate,
        "reproduce": _cmd_reproduce,
        "identify": _cmd_identify,
        "export": _cmd_export,
        "plot": _cmd_plot,
        "map": _cmd_map,
    }
    return handlers[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
