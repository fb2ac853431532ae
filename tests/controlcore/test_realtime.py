"""The loop's real-time set-up: one CPU per loop on a machine, never two loops on one."""

from __future__ import annotations

import functools
import math
import os

import pytest

from controlcore import realtime
from controlcore.loop_process import LoopProcess
from controlcore.safety import SafetyLimits
from controlcore.simrig import SimRig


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


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs")
def test_two_loop_processes_never_share_a_cpu(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("FLEXLAB_CPU_LOCK_DIR", str(tmp_path))
    before = os.sched_getaffinity(0)
    cpus = sorted(before)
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
