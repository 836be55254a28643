"""A server that halts on a full disk keeps its connections open a moment after the
refusal, so the refused site reads why (tests/faults/test_disk_full.py is the end to end
check; this pins the wait itself)."""

from __future__ import annotations

import errno


def test_no_halt_no_linger(make_server) -> None:  # type: ignore[no-untyped-def]
    slept: list[float] = []
    s = make_server()
    s.fed.linger_after_halt(1.0, slept.append)
    assert slept == []


def test_a_halt_lingers_what_is_left_of_the_window(make_server) -> None:  # type: ignore[no-untyped-def]
    slept: list[float] = []
    s = make_server()
    s.fed.halt(OSError(errno.ENOSPC, "No space left on device"))
    assert s.fed.halted is not None and s.fed.halted.errno == errno.ENOSPC
    s.fed.linger_after_halt(30.0, slept.append)
    assert len(slept) == 1 and 29.0 < slept[0] <= 30.0
    # Once the window has passed (here: a zero window), it returns at once.
    s.fed.linger_after_halt(0.0, slept.append)
    assert len(slept) == 1
