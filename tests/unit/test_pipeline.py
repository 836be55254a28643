"""The ordered worker both transfer ends use: order, errors, and a bounded queue."""

from __future__ import annotations

import threading

import pytest

from dvla.common.pipeline import BufferPool, OrderedWorker


def test_items_are_handled_in_order_and_finish_waits_for_all() -> None:
    seen: list[int] = []
    w = OrderedWorker(seen.append)
    for i in range(100):
        w.put(i)
    w.finish()
    assert seen == list(range(100))
    w.close()  # idempotent


def test_the_first_error_stops_the_work_and_reaches_the_caller() -> None:
    seen: list[int] = []

    def fn(i: int) -> None:
        if i == 3:
            raise ValueError("chunk 3 is corrupt")
        seen.append(i)

    w = OrderedWorker(fn)
    with pytest.raises(ValueError, match="chunk 3"):
        for i in range(50):
            w.put(i)
        w.finish()
    w.close()
    assert seen == [0, 1, 2]  # nothing after the failure is handled


def test_at_most_depth_items_wait() -> None:
    gate = threading.Event()
    started = threading.Event()

    def fn(i: int) -> None:
        started.set()
        gate.wait()

    w = OrderedWorker(fn, depth=2)
    w.put(0)
    started.wait(5)
    w.put(1)
    w.put(2)  # the queue is now full: a further put would block
    blocked = threading.Thread(target=w.put, args=(3,), daemon=True)
    blocked.start()
    blocked.join(0.2)
    assert blocked.is_alive()
    gate.set()
    blocked.join(5)
    assert not blocked.is_alive()
    w.finish()


def test_items_dropped_after_an_error_are_handed_to_drop() -> None:
    dropped: list[int] = []
    gate = threading.Event()

    def fn(i: int) -> None:
        gate.wait(5)
        raise ValueError("bad")

    w = OrderedWorker(fn, depth=4, drop=dropped.append)
    for i in range(4):
        w.put(i)
    gate.set()
    with pytest.raises(ValueError):
        w.finish()
    assert dropped == [1, 2, 3]


def test_a_buffer_pool_lends_at_most_its_count() -> None:
    pool = BufferPool(2, 16)
    a, b = pool.take(), pool.take()
    assert len(a) == len(b) == 16 and a is not b
    got: list[bytearray] = []
    waiter = threading.Thread(target=lambda: got.append(pool.take()), daemon=True)
    waiter.start()
    waiter.join(0.2)
    assert waiter.is_alive()  # none free: take waits
    pool.give(a)
    waiter.join(5)
    assert got == [a] and got[0] is a  # the same buffer, reused
