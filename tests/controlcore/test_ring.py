"""The lock-free sample ring: order, wrap-around, gaps, and shared memory across processes."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

from controlcore.ring import SampleRing


def test_rows_come_back_in_order_across_the_wrap() -> None:
    ring = SampleRing(64, 3)
    got, seq = [], 0
    for k in range(300):
        ring.append([k, 2 * k, 3 * k])
        if k % 7 == 0:
            rows, seq = ring.read_since(seq)
            got.extend(rows[:, 0].tolist())
    rows, seq = ring.read_since(seq)
    got.extend(rows[:, 0].tolist())
    assert got == list(range(300))
    assert seq == ring.seq == 300
    np.testing.assert_array_equal(ring.latest(), [299, 598, 897])


def test_a_reader_that_fell_behind_sees_the_gap() -> None:
    ring = SampleRing(32, 1)
    for k in range(100):
        ring.append([k])
    rows, nxt = ring.read_since(10)
    first = nxt - len(rows)
    assert first > 10  # rows 10.. were overwritten: the gap is visible
    assert rows[0, 0] == first and rows[-1, 0] == 99


def test_max_rows_pages_through() -> None:
    ring = SampleRing(64, 1)
    for k in range(20):
        ring.append([k])
    rows, nxt = ring.read_since(0, max_rows=8)
    assert rows[:, 0].tolist() == list(range(8)) and nxt == 8


def _writer(name: str, capacity: int, n: int) -> None:
    ring = SampleRing.attach(name, capacity, 2)
    # The attached side writes here only to prove the memory is shared.
    for k in range(n):
        ring.append([k, -k])
    ring.close()


def test_shared_memory_between_processes() -> None:
    ring = SampleRing(1024, 2, shared=True)
    try:
        proc = mp.get_context("spawn").Process(target=_writer, args=(ring.shm_name, 1024, 500))
        proc.start()
        proc.join(30)
        assert proc.exitcode == 0
        rows, nxt = ring.read_since(0)
        assert nxt == 500
        np.testing.assert_array_equal(rows[:, 0], np.arange(500))
        np.testing.assert_array_equal(rows[:, 1], -np.arange(500))
    finally:
        ring.close()
