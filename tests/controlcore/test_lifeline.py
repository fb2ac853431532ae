"""The loop thread's lifeline (controlcore.lifeline): a robust process-shared mutex.

Real processes (spawned, as the server spawns its loop), real signals. What is checked is
what the server relies on: no false alarm while the holder lives, an alarm when its thread
dies — whether the whole process is killed or only that thread ends — and none before the
holder has taken it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from typing import Any

import pytest

from controlcore.lifeline import Lifeline

CTX = mp.get_context("spawn")


def _holder(lifeline: Lifeline, held: Any, thread_ends: Any, release: Any) -> None:
    """A child: one thread holds the lifeline; it ends when ``thread_ends`` is set (the
    process lives on until ``release``), or the process is killed from outside."""

    def hold() -> None:
        lifeline.hold()
        held.set()
        thread_ends.wait()

    t = threading.Thread(target=hold)
    t.start()
    t.join()
    release.wait(30)


@pytest.fixture
def child() -> Any:
    lifeline = Lifeline(CTX)
    if not lifeline.usable:
        pytest.skip("no robust pthread mutexes on this platform (the sentinel is used)")
    events = [CTX.Event() for _ in range(3)]
    proc = CTX.Process(target=_holder, args=(lifeline, *events), daemon=True)
    proc.start()
    yield lifeline, proc, events
    events[2].set()
    proc.kill()
    proc.join(5)


def test_no_alarm_while_the_holder_lives_and_one_when_its_process_is_killed(child: Any) -> None:
    lifeline, proc, (held, _, _) = child
    assert held.wait(30)
    t0 = time.monotonic()
    assert lifeline.wait(0.2) is False  # alive: the wait runs to its timeout
    assert time.monotonic() - t0 >= 0.19  # it did block (in C, no polling)
    os.kill(proc.pid, signal.SIGKILL)
    assert lifeline.wait(10.0) is True
    assert lifeline.wait(0.0) is True  # a broken lifeline stays broken


def test_the_holder_thread_ending_breaks_it_while_the_process_lives(child: Any) -> None:
    lifeline, proc, (held, thread_ends, _) = child
    assert held.wait(30)
    thread_ends.set()
    assert lifeline.wait(10.0) is True
    # A thread's death, not the process's: the sentinel could not have told.
    assert proc.is_alive() and proc.exitcode is None


def test_no_alarm_before_anyone_holds_it() -> None:
    lifeline = Lifeline(CTX)
    if not lifeline.usable:
        pytest.skip("no robust pthread mutexes on this platform")
    assert lifeline.wait(0.05) is False
    assert lifeline.wait(0.05) is False  # and it can still be held afterwards
    lifeline.hold()  # this thread, now
    done: list[bool] = []
    waiter = threading.Thread(target=lambda: done.append(lifeline.wait(0.1)))
    waiter.start()
    waiter.join()
    assert done == [False]  # held by a live thread: no alarm
