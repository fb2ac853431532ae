"""The loop's real-time set-up: one CPU per loop on a machine, never two loops on one."""

from __future__ import annotations

import contextlib
import functools
import math
import multiprocessing as mp
import os
import re
import subprocess
import threading

import pytest

from controlcore import realtime
from controlcore.loop_process import LoopProcess
from controlcore.safety import SafetyLimits
from controlcore.simrig import SimRig
from devkit.cpus import MACHINE_CPUS


def test_claims_take_free_cpus_from_the_top_and_never_the_first(tmp_path) -> None:
    a = realtime.claim_cpu(tmp_path, cpus=[0, 1, 2])
    b = realtime.claim_cpu(tmp_path, cpus=[0, 1, 2])
    c = realtime.claim_cpu(tmp_path, cpus=[0, 1, 2])
    try:
        assert (a.cpu, b.cpu, c.cpu) == (2, 1, None)
        assert f"cpu 2 by pid {os.getpid()}" in c.note and "unpinned" in c.note
        b.release()
        again = realtime.claim_cpu(tmp_path, cpus=[0, 1, 2])
        assert again.cpu == 1  # a released CPU is free again
        again.release()
    finally:
        for claim in (a, b, c):
            claim.release()
    one = realtime.claim_cpu(tmp_path, cpus=[0])
    assert one.cpu is None and "1 CPU" in one.note


@pytest.mark.skipif(len(MACHINE_CPUS) < 2, reason="needs two CPUs")
def test_two_loop_processes_never_share_a_cpu(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("FLEXLAB_CPU_LOCK_DIR", str(tmp_path))
    before = os.sched_getaffinity(0)
    cpus = list(MACHINE_CPUS)
    lenient = SafetyLimits(
        max_consecutive_overruns=10**6, max_overruns_per_second=10**6, max_stall_s=math.inf
    )
    # On this shared machine a child confined to the one CPU left took 43 s to import numpy.
    kw = {"isolate_cpu": True, "spin_s": 0.0, "limits": lenient, "start_timeout_s": 180.0}
    factory = functools.partial(SimRig, clock="realtime")
    first = LoopProcess(factory, **kw)
    try:
        second = LoopProcess(factory, **kw)
        try:
            one, two = first.status().realtime, second.status().realtime
            assert one["cpu"] == cpus[-1]
            assert os.sched_getaffinity(first.pid) == {cpus[-1]}  # the child pinned itself
            assert cpus[-1] not in os.sched_getaffinity(0)  # ...and this thread moved off it
            if len(cpus) == 2:
                # Nothing left but the first CPU: the second loop says so and stays unpinned
                # rather than spinning beside the first one.
                assert two["cpu"] is None and f"cpu {cpus[-1]} by pid" in two["note"]
                assert cpus[-1] not in os.sched_getaffinity(second.pid)
            else:
                assert two["cpu"] not in (None, one["cpu"], cpus[0])
        finally:
            second.shutdown()
    finally:
        first.shutdown()
    assert os.sched_getaffinity(0) == before  # the caller's affinity is given back


def test_every_thread_moves_off_the_cpu_and_comes_back(tmp_path) -> None:
    """keep_caller_off pins threads started before it too (and so what they start later)."""
    if len(MACHINE_CPUS) < 2:
        pytest.skip("needs two CPUs")
    cpu = MACHINE_CPUS[-1]
    started, stop = threading.Event(), threading.Event()
    tid: list[int] = []

    def worker() -> None:
        tid.append(threading.get_native_id())
        started.set()
        stop.wait(30)

    thread = threading.Thread(target=worker, daemon=True)
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, set(MACHINE_CPUS))  # this thread may use every CPU ...
    thread.start()  # ... and so does the worker it starts
    try:
        assert started.wait(10)
        assert cpu in os.sched_getaffinity(tid[0])
        undo = realtime.keep_caller_off(cpu)
        assert cpu not in os.sched_getaffinity(tid[0])  # a thread started before the call
        assert cpu not in os.sched_getaffinity(0)
        undo()
        assert os.sched_getaffinity(tid[0]) == set(MACHINE_CPUS)
    finally:
        stop.set()
        thread.join(10)
        os.sched_setaffinity(0, before)


def test_a_failed_claim_names_the_held_cpus_and_runs_best_effort(tmp_path) -> None:
    first = realtime.claim_cpu(tmp_path, cpus=[0, 1])
    try:
        assert realtime.held_cpus(tmp_path) == {1}
        second = realtime.claim_cpu(tmp_path, cpus=[0, 1])
        assert second.cpu is None and second.avoid == {1} and second.keep_off == {1}
        assert "best-effort" in second.note and f"cpu 1 by pid {os.getpid()}" in second.note
        iso = second.to_dict()["isolation"]
        assert iso["level"] == "best_effort" and iso["server_kept_off"] == [1]
        assert first.to_dict()["isolation"]["level"] == "server"
    finally:
        first.release()
    assert realtime.held_cpus(tmp_path) == set()
    assert realtime.claim_cpu(tmp_path, cpus=[0]).to_dict()["isolation"]["level"] == "off"


def test_the_loop_process_reports_what_it_achieved() -> None:
    """setup_loop_process, in a child: its affinity and scheduler, as health reports them."""
    if len(MACHINE_CPUS) < 2:
        pytest.skip("needs two CPUs")
    cpu = MACHINE_CPUS[-1]
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        done = pool.apply(realtime.setup_loop_process, (cpu,))
    assert done["affinity"] == [cpu]
    expected = "SCHED_FIFO 10" if os.geteuid() == 0 else "SCHED_OTHER nice"
    assert done["scheduler"].startswith(expected), done
    assert "cpuset" not in done  # FLEXLAB_ISOLATE_CPU is not set in the suite


def test_contention_note_reads_the_load_and_steal() -> None:
    """Here (a test process, SCHED_OTHER) it also says the caller is not an isolated loop."""
    note = realtime.contention_note(0)
    cpus = ",".join(map(str, sorted(os.sched_getaffinity(0))))
    found = re.fullmatch(
        rf"likely CPU contention \(loop not isolated: cpus {cpus}, SCHED_OTHER nice -?\d+, "
        r"load (\d+\.\d+), (\d+) runnable, steal (\d+\.\d) % on cpu 0 over \d+ s\)",
        note,
    )
    assert found, note
    with open("/proc/loadavg") as f:
        load = float(f.read().split()[0])
    assert abs(float(found.group(1)) - load) < 5.0  # read a moment apart (5 s average)
    assert 0.0 <= float(found.group(3)) <= 100.0


@pytest.mark.skipif(os.geteuid() != 0, reason="a cpuset needs root")
def test_isolate_machine_moves_the_others_off_the_loop_cpu_and_back(tmp_path) -> None:
    """A real cgroup-v1 cpuset, with two sleeping processes standing in for the loop and for
    'every other process' (the real switch moves the whole machine: not in a test)."""
    root = realtime.cpuset_root()
    if root is None or len(MACHINE_CPUS) < 2:
        pytest.skip("no cgroup-v1 cpuset, or one CPU")
    cpu = MACHINE_CPUS[-1]
    prefix = f"flexlab-test{os.getpid()}"
    loop = subprocess.Popen(["sleep", "60"])
    other = subprocess.Popen(["sleep", "60"])
    try:
        os.sched_setaffinity(other.pid, set(MACHINE_CPUS))
        irqs = tmp_path / "irq"
        (irqs / "36").mkdir(parents=True)
        (irqs / "36" / "smp_affinity_list").write_text(f"0-{cpu}\n")
        done = realtime.isolate_machine(
            cpu, pids=[other.pid], prefix=prefix, root=root, loop_pid=loop.pid, irq_root=irqs
        )
        assert f"{prefix}-loop{cpu}" in done and "1 other processes moved" in done
        assert "1 interrupts moved" in done
        assert cpu not in {
            int(c) for c in (irqs / "36" / "smp_affinity_list").read_text().split(",")
        }
        assert cpu not in os.sched_getaffinity(other.pid)
        assert os.sched_getaffinity(loop.pid) == {cpu}
        # Inside its cpuset the other process cannot take the CPU back.
        os.sched_setaffinity(other.pid, set(MACHINE_CPUS))
        assert cpu not in os.sched_getaffinity(other.pid)
        realtime.release_machine(cpu, prefix=prefix, root=root)
        assert not (root / f"{prefix}-loop{cpu}").exists()
        if not (root / f"{prefix}-rest").exists():  # no other loop holds a CPU here
            os.sched_setaffinity(other.pid, set(MACHINE_CPUS))
            assert os.sched_getaffinity(other.pid) == set(MACHINE_CPUS)
    finally:
        for p in (loop, other):
            p.kill()
            p.wait()
        for name in (f"{prefix}-loop{cpu}", f"{prefix}-rest"):
            with contextlib.suppress(OSError):
                (root / name).rmdir()


def test_interrupts_are_steered_to_the_other_cpus(tmp_path) -> None:
    """move_irqs on a stand-in for /proc/irq: writable ones move, refused ones stay."""
    for irq, mask in (("36", "0-1\n"), ("38", "1\n"), ("40", "0\n")):
        (tmp_path / irq).mkdir()
        (tmp_path / irq / "smp_affinity_list").write_text(mask)
    (tmp_path / "41").mkdir()
    (tmp_path / "41" / "smp_affinity_list").mkdir()  # unwritable, as a managed IRQ's is
    assert realtime.move_irqs({0}, tmp_path) == 2  # 36 and 38; 40 is there already
    for irq in ("36", "38", "40"):
        assert (tmp_path / irq / "smp_affinity_list").read_text().strip() == "0"
