"""``flexlab emulator``: an emulated board on a pty, driven by control lines on stdin.

``main(argv)`` prints the port path as the first stdout line, then answers one JSON line per
control line read from stdin (``handle_command``): ``status``, ``silence on|off``,
``corrupt N``, ``latency S``, ``unplug``, ``replug``, ``estop on|off``, ``reset``, ``quit``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import sys
import threading
from typing import Any, TextIO

from ..sim import ActuatorOptions
from .board import EMULATOR_RATES_HZ
from .clocks import Clock
from .emulator import DeviceEmulator

__all__ = ["handle_command", "run_emulator", "build_parser", "main"]

_HELP = [
    "status",
    "silence on|off",
    "corrupt N (0 = off)",
    "latency SECONDS",
    "unplug",
    "replug",
    "estop on|off",
    "reset",
    "quit",
]


def _on_off(args: list[str]) -> bool:
    if not args or args[0].lower() not in ("on", "off", "1", "0", "true", "false"):
        raise ValueError("expected on|off")
    return args[0].lower() in ("on", "1", "true")


def handle_command(emu: DeviceEmulator, line: str) -> dict[str, Any]:
    """One control line (``status``, ``silence on``, ``corrupt 10``, …) → a JSON reply."""
    words = line.split()
    if not words:
        return {"ok": False, "error": "empty command"}
    cmd, args = words[0].lower(), words[1:]
    try:
        if cmd == "status":
            return {"ok": True, **emu.status()}
        if cmd in ("silence", "estop"):
            on = _on_off(args)
            (emu.set_silent if cmd == "silence" else emu.set_estop)(on)
        elif cmd == "corrupt":
            emu.set_corrupt_every(int(args[0]) if args else 0)
        elif cmd == "latency":
            emu.set_latency(float(args[0]) if args else 0.0)
        elif cmd == "unplug":
            emu.unplug()
        elif cmd == "replug":
            emu.replug()
        elif cmd == "reset":
            emu.reset()
        elif cmd == "help":
            return {"ok": True, "commands": _HELP}
        else:
            return {"ok": False, "error": f"unknown command {cmd!r}", "commands": _HELP}
    except (ValueError, IndexError) as exc:
        return {"ok": False, "error": str(exc)}
    return {"ok": True, **emu.status()}


def run_emulator(
    link: str | os.PathLike[str] | None = None,
    *,
    rate_hz: int = 1000,
    clock: Clock = "realtime",
    corrupt_every: int = 0,
    latency_s: float = 0.0,
    silent: bool = False,
    silence_after_s: float | None = None,
    drop_after_s: float | None = None,
    drop_for_s: float | None = None,
    backlash_rad: float = 0.0,
    coulomb_friction_nm: float = 0.0,
    delay_s: float = 0.0,
    gauge_noise_v: float = 0.0,
    seed: int | None = 0,
    rt_priority: int | None = None,
    control: TextIO | None = None,
    exit_on_eof: bool = False,
    out: TextIO | None = None,
    info: TextIO | None = None,
) -> int:
    """Run an emulator until ``quit`` on ``control`` or SIGINT/SIGTERM; returns an exit code.

    Prints the port path as the first line of ``out``, then one JSON line per control
    command. ``control`` reaching EOF stops it only with ``exit_on_eof`` (otherwise it keeps
    running until a signal). ``rt_priority`` asks for SCHED_FIFO on the device thread.
    """
    if clock == "virtual":
        raise ValueError("the CLI runs the realtime or lockstep clock")
    out = out or sys.stdout
    info = info or sys.stderr
    actuator = ActuatorOptions(
        backlash_rad=backlash_rad, coulomb_friction_nm=coulomb_friction_nm, delay_s=delay_s
    )
    emu = DeviceEmulator(
        link,
        rate_hz=rate_hz,
        clock=clock,
        actuator=actuator,
        gauge_noise_v=gauge_noise_v,
        seed=seed,
        rt_priority=rt_priority,
    )
    emu.set_corrupt_every(corrupt_every)
    emu.set_latency(latency_s)
    emu.set_silent(silent)
    done = threading.Event()
    timers: list[threading.Timer] = []

    def _schedule(delay: float, fn: Any) -> None:
        t = threading.Timer(delay, fn)
        t.daemon = True
        t.start()
        timers.append(t)

    if silence_after_s is not None:
        _schedule(silence_after_s, lambda: emu.set_silent(True))
    if drop_after_s is not None:
        _schedule(drop_after_s, emu.unplug)
        if drop_for_s is not None:
            _schedule(drop_after_s + drop_for_s, emu.replug)

    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: done.set())
    if rt_priority is not None and hasattr(os, "sched_setscheduler"):
        # The whole process, before any thread starts (threads inherit the policy): a FIFO
        # device thread waiting for the GIL held by a normal-priority thread would invert.
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        except (OSError, ValueError):
            pass
    sys.setswitchinterval(2e-4)  # a thread holding the GIL yields it to the device thread fast
    gc.collect()
    gc.freeze()  # startup objects (numpy, scipy, the model) never trigger a long collection
    try:
        port = emu.start()
        print(port, file=out, flush=True)
        print(
            f"flexlink emulator: {port} -> {emu.pty_name}, {rate_hz} Hz, {clock} clock; "
            f"commands on stdin: {', '.join(_HELP)}",
            file=info,
            flush=True,
        )
        if control is not None:
            reader = threading.Thread(
                target=_control_loop, args=(emu, control, out, done, exit_on_eof), daemon=True
            )
            reader.start()
        while not done.wait(3600.0):  # no periodic wakeups: they would contend for the GIL
            pass
    finally:
        for t in timers:
            t.cancel()
        emu.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _control_loop(
    emu: DeviceEmulator,
    control: TextIO,
    out: TextIO,
    done: threading.Event,
    exit_on_eof: bool = False,
) -> None:
    for line in control:
        if not line.strip():
            continue
        if line.split()[0].lower() in ("quit", "exit"):
            print(json.dumps({"ok": True, "bye": True}), file=out, flush=True)
            done.set()
            return
        print(json.dumps(handle_command(emu, line)), file=out, flush=True)
    # EOF: a child driven over stdin stops with its parent; a backgrounded emulator (no
    # stdin) keeps running until a signal.
    if exit_on_eof:
        done.set()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flexlab emulator",
        description="FlexLink DAQ emulator on a pseudo-terminal (protocol v1, SimRig behind).",
    )
    ap.add_argument("--link", help="stable path to symlink to the pty (e.g. /tmp/flexlink0)")
    ap.add_argument(
        "--rate",
        type=int,
        default=1000,
        choices=EMULATOR_RATES_HZ,
        help="default sample rate [Hz] (a host HELLO may change it)",
    )
    ap.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    ap.add_argument(
        "--corrupt-every",
        type=int,
        default=0,
        metavar="N",
        help="flip a bit in every Nth transmitted frame",
    )
    ap.add_argument("--latency-ms", type=float, default=0.0, help="hold every frame this long")
    ap.add_argument("--silent", action="store_true", help="start without answering")
    ap.add_argument("--silence-after", type=float, metavar="S", help="stop answering after S s")
    ap.add_argument("--drop-after", type=float, metavar="S", help="unplug after S s")
    ap.add_argument("--drop-for", type=float, metavar="S", help="replug S s after unplugging")
    ap.add_argument("--backlash", type=float, default=0.0, help="gear backlash [rad]")
    ap.add_argument("--coulomb", type=float, default=0.0, help="hub Coulomb friction [N m]")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="actuator transport delay")
    ap.add_argument("--gauge-noise", type=float, default=0.0, help="gauge noise [V rms]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-control", action="store_true", help="ignore stdin")
    ap.add_argument("--exit-on-eof", action="store_true", help="quit when stdin closes")
    ap.add_argument(
        "--rt-priority",
        type=int,
        metavar="P",
        help="SCHED_FIFO priority for the device thread (needs CAP_SYS_NICE)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """``flexlab emulator``: print the port path, then obey control lines on stdin."""
    args = build_parser().parse_args(argv)
    return run_emulator(
        args.link,
        rate_hz=args.rate,
        clock=args.clock,
        corrupt_every=args.corrupt_every,
        latency_s=args.latency_ms / 1000.0,
        silent=args.silent,
        silence_after_s=args.silence_after,
        drop_after_s=args.drop_after,
        drop_for_s=args.drop_for,
        backlash_rad=args.backlash,
        coulomb_friction_nm=args.coulomb,
        delay_s=args.delay_ms / 1000.0,
        gauge_noise_v=args.gauge_noise,
        seed=args.seed,
        rt_priority=args.rt_priority,
        control=None if args.no_control else sys.stdin,
        exit_on_eof=args.exit_on_eof,
    )
