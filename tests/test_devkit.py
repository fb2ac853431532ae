"""The shared harness's CPU placement: the test process keeps off the loop's CPU exactly while
a test server runs, and what runs beside the servers never uses it."""

from __future__ import annotations

import os
import subprocess

import pytest

from devkit import cpus

pytestmark = pytest.mark.skipif(cpus.LOOP_CPU is None, reason="needs two CPUs")


def test_the_test_process_keeps_off_the_loop_cpu_while_a_server_runs() -> None:
    stand_in = subprocess.Popen(["sleep", "60"])  # a server's process, as far as this goes
    before = os.sched_getaffinity(0)
    try:
        cpus.server_started(stand_in)
        assert cpus.LOOP_CPU not in os.sched_getaffinity(0)
        cpus.server_stopped()  # it still runs: nothing changes
        assert cpus.LOOP_CPU not in os.sched_getaffinity(0)
    finally:
        stand_in.kill()
        stand_in.wait()
    cpus.server_stopped()
    assert os.sched_getaffinity(0) == before


def test_what_runs_beside_the_servers_never_takes_the_loop_cpu() -> None:
    child = subprocess.Popen(["sleep", "60"], preexec_fn=cpus.beside_preexec(5))
    try:
        assert os.sched_getaffinity(child.pid) == set(cpus.suite_cpus())
        assert os.getpriority(os.PRIO_PROCESS, child.pid) >= 5
    finally:
        child.kill()
        child.wait()
    with cpus.suite_only():
        inside = subprocess.Popen(["sleep", "60"])
    try:
        assert cpus.LOOP_CPU not in os.sched_getaffinity(inside.pid)
    finally:
        inside.kill()
        inside.wait()
    assert cpus.LOOP_CPU in os.sched_getaffinity(0)  # the caller's own set is given back
