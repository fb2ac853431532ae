"""The real-time set-up of a control loop process, in one place.

- ``claim_cpu()``: choose a CPU for a loop that no other FlexLink loop on this machine holds
  (one lock file per CPU, ``fcntl.flock``, released by the kernel when the holder exits, even
  on SIGKILL). The first CPU is never claimed: the servers' threads, browsers and the rest of
  the machine keep it. When every other CPU is held, the claim says so (``cpu=None``, a
  ``note`` naming the holders, ``avoid`` the CPUs they hold) and the loop runs best-effort:
  unpinned on the CPUs no loop holds, never spinning beside another loop.
- ``keep_caller_off(cpus)``: pin every thread of this process (and so the threads and
  processes they start later: uvicorn's, viser's, the scene's) to the other CPUs.
- ``setup_loop_process(cpu)``: in the loop's process — affinity, priority, switch interval,
  and, where the operator allows it (root and ``FLEXLAB_ISOLATE_CPU=1``), every other process
  of the machine moved off the loop's CPU through a cgroup-v1 cpuset (``isolate_machine``);
  ``setup_loop_thread(s)``: the switch interval for a loop thread inside a server.
- ``contention_note()``: the load and steal time now, for a FAULT reason that blames a
  stall on CPU contention.
- ``freeze_heap()``: after start-up, move every object out of the collector's sight.
- ``child_environment()``: one BLAS thread in a loop process.

Why the CPU must be the loop's alone: on this 2-core VM a pinned SCHED_FIFO loop was late by
up to 8 ms with normal-priority hogs free to run on its CPU, and by 0.19 ms with the same hogs
kept on the other CPU (issue 22's probe). Priority alone does not protect it.
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "CpuClaim",
    "ISOLATE_ENV",
    "SWITCH_INTERVAL_S",
    "child_environment",
    "claim_cpu",
    "contention_note",
    "cpu_lock_dir",
    "cpuset_root",
    "freeze_heap",
    "held_cpus",
    "isolate_machine",
    "keep_caller_off",
    "move_irqs",
    "release_machine",
    "setup_loop_process",
    "setup_loop_thread",
]

#: The loop process's interpreter switch interval [s]: a command thread that computes holds
#: the GIL for at most this long before the loop thread takes it back.
SWITCH_INTERVAL_S = 2e-4
_PRIORITY = -10  # nice value of a loop process (needs root or CAP_SYS_NICE; else ignored)
_RT_PRIORITY = 10  # SCHED_FIFO priority of a pinned loop process (same rule), below the kernel's
#: The operator's switch: with it (and root) a pinned loop moves every other process of the
#: machine off its CPU. Off by default: it confines processes that are not FlexLink's.
ISOLATE_ENV = "FLEXLAB_ISOLATE_CPU"
_CPUSET_PREFIX = "flexlab"  # cpusets <prefix>-rest (everything else) and <prefix>-loop<N>


@dataclass
class CpuClaim:
    """A CPU held for one loop (``cpu=None``: none could be had, ``note`` says why).

    ``avoid``: the CPUs other loops held when this claim failed (a best-effort loop and its
    server keep off them). ``loop``: what the loop process achieved, as
    ``setup_loop_process`` reported it (affinity, scheduler, cpuset), once it started.
    """

    cpu: int | None
    note: str = ""
    avoid: frozenset[int] = frozenset()
    loop: dict[str, Any] = field(default_factory=dict)
    _fd: int | None = field(default=None, repr=False)

    @property
    def keep_off(self) -> frozenset[int]:
        """The CPUs this server's own threads and children keep off."""
        return frozenset({self.cpu}) if self.cpu is not None else self.avoid

    @property
    def level(self) -> str:
        """``machine``: every other process off the loop's CPU (cpuset); ``server``: this
        server's threads and children off it; ``best_effort``: no free CPU, the loop shares
        one with the rest (off other loops' CPUs); ``off``: not asked for, or one CPU."""
        if self.cpu is None:
            return "best_effort" if self.avoid else "off"
        return "machine" if self.loop.get("cpuset") else "server"

    def release(self) -> None:
        if self._fd is not None:
            if self.loop.get("cpuset") and self.cpu is not None:
                with contextlib.suppress(OSError):
                    release_machine(self.cpu)
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def to_dict(self) -> dict[str, Any]:
        return {"cpu": self.cpu, "note": self.note, "isolation": self.isolation()}

    def isolation(self) -> dict[str, Any]:
        """What keeps other work off the loop's CPU (``GET /api/health`` reports it)."""
        return {
            "level": self.level,
            "loop_cpus": self.loop.get("affinity"),
            "scheduler": self.loop.get("scheduler"),
            "server_kept_off": sorted(self.keep_off),
            "machine": self.loop.get("cpuset") or self.loop.get("cpuset_note", ""),
        }


def cpu_lock_dir() -> Path:
    """Where the per-CPU lock files live: machine-wide, so two users' servers see each other
    (``FLEXLAB_CPU_LOCK_DIR`` overrides)."""
    given = os.environ.get("FLEXLAB_CPU_LOCK_DIR")
    return Path(given) if given else Path(tempfile.gettempdir()) / "flexlab-cpu"


def _allowed_cpus() -> list[int]:
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


#: The process's CPUs at start-up, before ``keep_caller_off`` narrowed any thread's set.
_PROCESS_CPUS = _allowed_cpus()


def claim_cpu(directory: Path | None = None, cpus: list[int] | None = None) -> CpuClaim:
    """Hold the highest allowed CPU but the first that no other loop holds.

    When every such CPU is held the claim fails, with ``avoid`` naming them: the caller keeps
    off them (``keep_caller_off(claim.keep_off)``) before it starts the loop.
    """
    cpus = sorted(cpus) if cpus is not None else _PROCESS_CPUS
    if len(cpus) < 2:
        return CpuClaim(None, f"{len(cpus)} CPU available: the loop shares it, unpinned")
    directory = directory or cpu_lock_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        os.chmod(directory, 0o1777)  # every user's loops lock here
    except OSError:
        pass  # made by another user; their mode stands
    _heal_cpuset(directory)
    held: list[str] = []
    taken: set[int] = set()
    for cpu in reversed(cpus[1:]):
        path = directory / f"cpu{cpu}.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            held.append(f"cpu {cpu}: {exc.strerror}")
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            held.append(f"cpu {cpu} by pid {holder}")
            taken.add(cpu)
            continue
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return CpuClaim(cpu, "", _fd=fd)
    return CpuClaim(
        None,
        f"every loop CPU is held by another loop ({', '.join(held)}): this loop runs "
        "best-effort, unpinned, on the CPUs no loop holds, beside the server and the rest",
        frozenset(taken),
    )


def held_cpus(directory: Path | None = None) -> set[int]:
    """The CPUs some live loop holds now (their lock files are locked)."""
    directory = directory or cpu_lock_dir()
    out: set[int] = set()
    for path in directory.glob("cpu*.lock"):
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            with contextlib.suppress(ValueError):
                out.add(int(path.stem[3:]))
        finally:
            os.close(fd)  # drops the shared lock just taken, if it was
    return out


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def keep_caller_off(cpus: int | Iterable[int]) -> Callable[[], None]:
    """Pin every thread of this process to its allowed CPUs but ``cpus``; returns an undo.

    Every thread, not only the caller's: one started before the claim (a database writer,
    an executor's worker) would otherwise keep running on the loop's CPU, and so would every
    thread and process it starts later.
    """
    avoid = {cpus} if isinstance(cpus, int) else set(cpus)
    before: dict[int, set[int]] = {}
    for tid in _threads():
        try:
            allowed = os.sched_getaffinity(tid)
            if allowed & avoid and allowed - avoid:
                os.sched_setaffinity(tid, allowed - avoid)
                before[tid] = allowed
        except OSError:
            continue  # the thread ended meanwhile

    def undo() -> None:
        for tid, allowed in before.items():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, allowed)

    return undo


# --- the machine's other processes, through a cgroup-v1 cpuset ------------------------------
def cpuset_root() -> Path | None:
    """Where the cgroup-v1 cpuset hierarchy is mounted, or None."""
    try:
        with open("/proc/mounts") as f:
            for line in f:
                parts = line.split()
                if len(parts) > 3 and parts[2] == "cgroup" and "cpuset" in parts[3].split(","):
                    return Path(parts[1])
    except OSError:
        pass
    return None


def _parse_cpus(text: str) -> set[int]:
    out: set[int] = set()
    for part in text.strip().split(","):
        if "-" in part:
            lo, hi = part.split("-")
            out.update(range(int(lo), int(hi) + 1))
        elif part:
            out.add(int(part))
    return out


def _cpu_list(cpus: Iterable[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus))


def _make_cpuset(root: Path, name: str, cpus: set[int]) -> Path:
    path = root / name
    path.mkdir(exist_ok=True)
    if not (path / "cpuset.mems").read_text().strip():
        (path / "cpuset.mems").write_text((root / "cpuset.mems").read_text())
    (path / "cpuset.cpus").write_text(_cpu_list(cpus))
    return path


def _move(pids: Iterable[int], target: Path) -> int:
    """Move processes into a cpuset; those that cannot move (per-CPU kernel threads, gone)
    stay. Returns how many moved."""
    moved = 0
    for pid in pids:
        try:
            (target / "cgroup.procs").write_text(str(pid))
            moved += 1
        except OSError:
            continue
    return moved


def _procs(cpuset: Path) -> list[int]:
    try:
        return [int(x) for x in (cpuset / "cgroup.procs").read_text().split()]
    except OSError:
        return []


def isolate_machine(
    cpu: int,
    *,
    pids: Iterable[int] | None = None,
    prefix: str = _CPUSET_PREFIX,
    root: Path | None = None,
    loop_pid: int | None = None,
    irq_root: Path | None = None,
) -> str:
    """Give ``cpu`` to the loop alone: the loop process (``loop_pid``, default this one)
    into cpuset ``<prefix>-loop<cpu>``, every other process (``pids``, default every one in
    the root cpuset) into ``<prefix>-rest``, whose CPUs are the machine's but those a loop
    holds, and every device interrupt there too (``move_irqs``; only for the whole machine,
    or into ``irq_root`` when given). Returns what was done; raises OSError where it cannot
    (not root, no cpuset).

    New processes stay where their parent is, so what starts later stays off the CPU too.
    """
    root = root or cpuset_root()
    if root is None:
        raise OSError("no cgroup-v1 cpuset hierarchy is mounted")
    every = _parse_cpus((root / "cpuset.cpus").read_text())
    loops = (held_cpus() | {cpu}) & every
    rest_cpus = every - loops
    if not rest_cpus:
        raise OSError("no CPU would be left for the other processes")
    rest = _make_cpuset(root, f"{prefix}-rest", rest_cpus)
    mine = _make_cpuset(root, f"{prefix}-loop{cpu}", {cpu})
    me = os.getpid() if loop_pid is None else loop_pid
    (mine / "cgroup.procs").write_text(str(me))
    others = [p for p in (_procs(root) if pids is None else pids) if p != me]
    moved = _move(others, rest)
    irqs = move_irqs(rest_cpus, irq_root) if pids is None or irq_root is not None else 0
    return (
        f"cpuset {mine.name}: cpu {cpu} for the loop alone; {moved} other processes moved to "
        f"{rest.name} (cpus {_cpu_list(rest_cpus)}); {irqs} interrupts moved there"
    )


def move_irqs(cpus: set[int], irq_root: Path | None = None) -> int:
    """Steer every device interrupt that allows it to ``cpus`` (``/proc/irq/N/
    smp_affinity_list``); returns how many moved. On this VM the disk's and the network's
    interrupts were all delivered to CPU 1, the loop's (127,741 disk interrupts there, none
    on CPU 0); kernel-managed ones refuse the write and stay."""
    irq_root = irq_root or Path("/proc/irq")
    moved = 0
    for path in irq_root.glob("*/smp_affinity_list"):
        try:
            if _parse_cpus(path.read_text()) == cpus:
                continue
            path.write_text(_cpu_list(cpus))
            moved += 1
        except (OSError, ValueError):
            continue
    return moved


def release_machine(cpu: int, *, prefix: str = _CPUSET_PREFIX, root: Path | None = None) -> None:
    """Undo ``isolate_machine`` for ``cpu``: the CPU goes back to the rest; once no loop
    holds a CPU, every process goes back to the root cpuset and the cpusets are removed."""
    root = root or cpuset_root()
    if root is None:
        return
    rest, mine = root / f"{prefix}-rest", root / f"{prefix}-loop{cpu}"
    every = _parse_cpus((root / "cpuset.cpus").read_text())
    still = (held_cpus() - {cpu}) & every
    _move(_procs(mine), root)
    with contextlib.suppress(OSError):
        mine.rmdir()
    if not rest.is_dir():
        return
    if still:
        (rest / "cpuset.cpus").write_text(_cpu_list(every - still))
    else:
        _dissolve(root, prefix)


def _dissolve(root: Path, prefix: str) -> None:
    """Every process of ``<prefix>-rest`` back to the root cpuset, the cpuset gone, and the
    interrupts free to reach every CPU again."""
    rest = root / f"{prefix}-rest"
    _move(_procs(rest), root)
    with contextlib.suppress(OSError):
        rest.rmdir()
    if prefix == _CPUSET_PREFIX:  # the machine's own isolation (never a test's)
        with contextlib.suppress(OSError, ValueError):
            move_irqs(_parse_cpus((root / "cpuset.cpus").read_text()))


def _heal_cpuset(directory: Path) -> None:
    """A loop killed with its server leaves its cpusets behind: give back every CPU no live
    loop holds (root only; silently nothing otherwise)."""
    root = cpuset_root()
    if root is None or not (root / f"{_CPUSET_PREFIX}-rest").is_dir():
        return
    held = held_cpus(directory)
    with contextlib.suppress(OSError, ValueError):
        for path in root.glob(f"{_CPUSET_PREFIX}-loop*"):
            if int(path.name.rsplit("loop", 1)[1]) not in held and not _procs(path):
                path.rmdir()
        if held:
            every = _parse_cpus((root / "cpuset.cpus").read_text())
            (root / f"{_CPUSET_PREFIX}-rest" / "cpuset.cpus").write_text(_cpu_list(every - held))
        else:
            _dissolve(root, _CPUSET_PREFIX)


# --- what still reaches the loop -------------------------------------------------------------
def _cpu_times() -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu"):
                    name, *vals = line.split()
                    out[name] = [int(v) for v in vals]
    except OSError:
        pass
    return out


_BASELINE: tuple[float, dict[str, list[int]]] = (time.monotonic(), _cpu_times())


def contention_note(cpu: int | None = None) -> str:
    """The machine's load and the steal time since this process started (of ``cpu``, or of
    every CPU), for a FAULT reason: "likely CPU contention (load 5.2, 9 runnable, steal
    3 % on cpu 1)". Reads /proc (tens of µs): call it once, at a fault, never per cycle."""
    allowed = _allowed_cpus()
    if cpu is None and len(allowed) == 1:
        cpu = allowed[0]  # a pinned loop: its own CPU's steal
    parts: list[str] = []
    if len(allowed) != 1 or not _scheduler().startswith("SCHED_FIFO"):
        # No CPU of its own (another loop holds it, or isolation is off): say so first.
        parts.append(f"loop not isolated: cpus {_cpu_list(allowed)}, {_scheduler()}")
    try:
        with open("/proc/loadavg") as f:
            fields = f.read().split()
        parts.append(f"load {fields[0]}")
        parts.append(f"{int(fields[3].split('/')[0])} runnable")
    except (OSError, IndexError, ValueError):
        pass
    name = f"cpu{cpu}" if cpu is not None else "cpu"
    then, now = _BASELINE[1].get(name), _cpu_times().get(name)
    if then and now and len(now) > 7:
        total = sum(now[:8]) - sum(then[:8])
        if total > 0:
            steal = 100.0 * (now[7] - then[7]) / total
            where = f"cpu {cpu}" if cpu is not None else "all CPUs"
            parts.append(
                f"steal {steal:.1f} % on {where} over {time.monotonic() - _BASELINE[0]:.0f} s"
            )
    if not parts:
        return ""
    return "likely CPU contention (" + ", ".join(parts) + ")"


#: Environment of a loop process: one BLAS/OpenMP thread. Its matrices are tiny, and on a
#: loaded machine a BLAS thread pool made them ~20× slower (H6 measured 1.9 → 41 ms).
_CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def child_environment() -> Iterator[None]:
    """Around starting a loop process: it inherits ``_CHILD_ENV`` (numpy reads it at import,
    which in a spawned child happens before any of its code runs)."""
    saved = {k: os.environ.get(k) for k in _CHILD_ENV}
    os.environ.update(_CHILD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def setup_loop_process(cpu: int | None) -> dict[str, Any]:
    """In the loop's process, before anything else: a core of its own (if claimed), a higher
    weight than the server's threads where allowed, and a short switch interval. With
    ``FLEXLAB_ISOLATE_CPU=1`` (and root), every other process leaves that core too.

    The command thread and the loop thread share this process's GIL and this one CPU (on
    another CPU the command thread, holding the GIL, gets preempted by the server's threads
    and stalls the loop for milliseconds). Returns what it achieved (``CpuClaim.loop``).
    """
    done: dict[str, Any] = {}
    if cpu is not None:
        if os.environ.get(ISOLATE_ENV) == "1":
            try:
                done["cpuset"] = isolate_machine(cpu)
            except OSError as exc:
                done["cpuset_note"] = f"{ISOLATE_ENV}=1 but the machine was not isolated: {exc}"
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError:
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, 0, _PRIORITY)
        except OSError:
            pass  # not root: the loop still runs, only less protected
        try:
            # Real-time FIFO on its own CPU: a browser's software WebGL beside the server
            # (root raises its own priority) then cannot stall a cycle. The loop sleeps most
            # of each period; sched_rt_runtime_us keeps a share of the CPU for others.
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(_RT_PRIORITY))
        except (OSError, AttributeError):
            pass  # not permitted (no root / CAP_SYS_NICE, or a container without RT)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    global _BASELINE
    _BASELINE = (time.monotonic(), _cpu_times())  # steal counted from the loop's start
    done["affinity"] = _allowed_cpus()
    done["scheduler"] = _scheduler()
    return done


def _scheduler() -> str:
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
        return f"SCHED_OTHER nice {os.getpriority(os.PRIO_PROCESS, 0)}"
    except (OSError, AttributeError):
        return "unknown"


def setup_loop_thread(switch_interval_s: float) -> None:
    """For a loop thread inside a server process: Python's default 5 ms switch interval would
    let any busy thread delay a cycle by 5 ms."""
    sys.setswitchinterval(switch_interval_s)


def freeze_heap() -> None:
    """Everything built so far lives as long as the process: move it out of the collector's
    sight, so that a collection triggered by a command's garbage scans only young objects
    (a full collection over numpy/scipy/pydantic's objects holds the GIL for ~10 ms)."""
    gc.collect()
    gc.freeze()
