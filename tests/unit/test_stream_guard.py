"""The stream guard (server/streams.py): bounded streams, one per site and kind, and a
watchdog that cuts streams off when they make no progress. A fake clock and fake call
contexts: the guard's decisions, without a network."""

from __future__ import annotations

import pytest

from dvla.server.sites import FederationError
from dvla.server.streams import MAX_UNIDENTIFIED_PER_CONNECTION, StreamGuard


class Ctx:
    def __init__(self) -> None:
        self.cancelled = 0

    def cancel(self) -> None:
        self.cancelled += 1


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def setup() -> tuple[StreamGuard, Clock, list[str]]:
    clock, refused = Clock(), []
    guard = StreamGuard(3, first_message_s=5, stall_s=20, on_refuse=refused.append, clock=clock)
    return guard, clock, refused


def test_unidentified_streams_are_bounded_overall_and_per_connection(setup) -> None:  # type: ignore[no-untyped-def]
    guard, _, _ = setup
    tickets = [guard.open(Ctx(), f"conn-{i}") for i in range(3)]
    with pytest.raises(FederationError) as err:
        guard.open(Ctx(), "conn-9")
    assert err.value.code == "RESOURCE_EXHAUSTED" and err.value.reason == "too_many_streams"
    tickets[0].close()
    tickets[0].close()  # idempotent
    guard.open(Ctx(), "conn-9")
    tickets[1].bind("upload", "site-a")  # identified streams do not count
    tickets[2].bind("download", "site-a")
    guard.open(Ctx(), "conn-9")
    assert guard.open_streams == 4
    one = StreamGuard(100, 5, 20, lambda _r: None)
    for _ in range(MAX_UNIDENTIFIED_PER_CONNECTION):
        one.open(Ctx(), "conn-1")
    with pytest.raises(FederationError, match="this connection"):
        one.open(Ctx(), "conn-1")
    one.open(Ctx(), "conn-2")


def test_silent_and_stalled_streams_are_cut_off(setup) -> None:  # type: ignore[no-untyped-def]
    guard, clock, refused = setup
    silent, talking = Ctx(), Ctx()
    guard.open(silent, "c1")
    t = guard.open(talking, "c2")
    t.progress()
    clock.t = 5.1
    assert [x.context for x in guard.sweep()] == [silent]
    assert silent.cancelled == 1 and talking.cancelled == 0
    clock.t = 20.0
    t.progress()  # progress resets the clock
    clock.t = 39.9
    assert guard.sweep() == []
    clock.t = 40.1
    assert [x.context for x in guard.sweep()] == [talking]
    assert guard.sweep() == []  # cancelled once
    assert refused == ["stream_first_message_timeout", "stream_stalled"]


def test_one_upload_per_site_and_a_newer_download_replaces_the_older() -> None:
    refused: list[str] = []
    guard = StreamGuard(3, 5, 20, refused.append)
    up = guard.open(Ctx(), "conn-1")
    up.bind("upload", "site-a")
    with pytest.raises(FederationError) as err:
        guard.open(Ctx(), "conn-1").bind("upload", "site-a")
    assert err.value.reason == "concurrent_stream"
    old_ctx = Ctx()
    old = guard.open(old_ctx, "conn-1")
    old.bind("download", "site-a")
    up.close()
    new = guard.open(Ctx(), "conn-1")
    new.bind("download", "site-a")
    assert old_ctx.cancelled == 1 and refused == ["replaced_stream"]
    old.bind("download", "site-a")  # binding again (posted ahead, after its wait)
    assert refused == ["replaced_stream"]  # takes nothing back from the new stream
    old.close()  # the replaced stream ends: the new one keeps its place
    other = guard.open(Ctx(), "conn-1")
    other.bind("upload", "site-b")  # other sites are not affected
    new.close()
    guard.open(Ctx(), "conn-1").bind("download", "site-a")
