"""The initial digest computed beside the port binding (server/pending_digest.py): a
bounded wait, a retryable refusal past it, and failures that reach whoever stops the
server."""

from __future__ import annotations

import threading

import pytest

from dvla.server.pending_digest import DigestFailed, PendingDigest
from dvla.server.sites import FederationError


def _gated(value: str = "ab" * 32) -> tuple[PendingDigest, threading.Event]:
    gate = threading.Event()

    def compute() -> str:
        assert gate.wait(timeout=30)
        return value

    return PendingDigest(compute, "the experiment's 10 parameters").start(), gate


def _recorder() -> tuple[list[DigestFailed], threading.Event]:
    return [], threading.Event()


def test_a_wait_past_its_bound_is_a_retryable_refusal_then_the_digest_answers() -> None:
    d, gate = _gated()
    with pytest.raises(FederationError) as e:
        d.wait(0)
    assert (e.value.code, e.value.reason) == ("UNAVAILABLE", "scope_digest_pending")
    assert "still computing the initial digest of the experiment's 10 parameters" in str(e.value)
    gate.set()
    assert d.wait(30) == "ab" * 32 and d.done


def test_a_failure_reaches_the_callback_and_every_waiter() -> None:
    def broken() -> str:
        raise OSError("disk gone")

    got, called = _recorder()
    d = PendingDigest(broken, "the scope")
    d.on_failure(got.append)
    d.on_failure(lambda _: called.set())
    d.start()
    with pytest.raises(FederationError) as e:
        d.wait(30)
    assert e.value.reason == "scope_digest_failed"
    assert called.wait(30)
    assert len(got) == 1 and "OSError: disk gone" in str(got[0])
    late: list[DigestFailed] = []
    d.on_failure(late.append)  # registered after the failure: called at once
    assert late == got


def test_a_resumed_checkpoint_of_other_initial_weights_fails_once_known() -> None:
    d, gate = _gated("cd" * 32)
    got, called = _recorder()
    d.on_failure(got.append)
    d.on_failure(lambda _: called.set())
    d.expect("ef" * 32, "the checkpoint started from other initial weights")
    gate.set()
    with pytest.raises(FederationError):
        d.wait(30)
    assert called.wait(30)
    assert [str(e) for e in got] == ["the checkpoint started from other initial weights"]
    with pytest.raises(ValueError, match="other weights"):  # known already: raised at once
        ok, gate2 = _gated("cd" * 32)
        gate2.set()
        ok.wait(30)
        ok.expect("ef" * 32, "other weights")
