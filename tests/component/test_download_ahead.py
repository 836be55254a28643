"""A download posted ahead of its round (``DownloadRequest.wait_s``): the server holds
the stream until the round opens, then streams it as any download; one that finds no
round for its site ends with the reason, uncounted. Over gRPC against the in-process
server."""

from __future__ import annotations

import threading
import time
from typing import Any

import grpc
import pytest

from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import Server, WireSite, two_sites_in_round


def _reason(err: grpc.RpcError) -> str:
    return dict(err.trailing_metadata() or ()).get("dvla-reason", "")  # type: ignore[attr-defined]


def _summary(msgs: list[Any]) -> tuple[pb.StreamHeader, list[tuple[int, bytes]], bytes]:
    """Header (less its digest: there only if the encode was over when the stream
    began), chunks and the trailer's digest."""
    header = pb.StreamHeader()
    header.CopyFrom(msgs[0].header)
    header.ClearField("sha256")
    chunks = [(m.chunk.seq, bytes(m.chunk.frame)) for m in msgs if m.WhichOneof("item") == "chunk"]
    return header, chunks, msgs[-1].trailer.sha256


def _post(s: Server, site: WireSite, round: int, wait_s: float) -> Any:
    return s.stub.Download(
        pb.DownloadRequest(
            site_id=site.site_id, session_token=site.token, round=round, wait_s=wait_s
        ),
        timeout=30,
    )


def test_a_download_posted_ahead_is_held_until_its_round_opens(make_server) -> None:  # type: ignore[no-untyped-def]
    s, a, b = two_sites_in_round(make_server)
    call = _post(s, a, 2, 20.0)  # round 1 is still open: round 2's download waits
    got: list[Any] = []
    errors: list[BaseException] = []

    def read() -> None:
        try:
            got.extend(call)
        except BaseException as err:  # reported below
            errors.append(err)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(0.5)
    assert reader.is_alive() and not got  # held: nothing while round 1 runs
    assert a.upload_delta(1, 0.01).committed
    assert b.upload_delta(1, 0.03).committed
    reader.join(20)
    assert not errors and not reader.is_alive()
    # Round 2 opened and the held stream carried its broadcast: the same messages as a
    # download asked for once the plan is in.
    assert b.wait(after=1).plan.round == 2
    fresh = list(
        s.stub.Download(
            pb.DownloadRequest(site_id="site-b", session_token=b.token, round=2), timeout=30
        )
    )
    held, now = _summary(got), _summary(fresh)
    assert held == now and held[1] and len(held[2]) == 32
    assert s.rejected("round_not_open") == 0 and s.rejected("replaced_stream") == 0


def test_a_download_posted_ahead_that_finds_no_round_ends_uncounted(make_server) -> None:  # type: ignore[no-untyped-def]
    s, a, _ = two_sites_in_round(make_server)
    t0 = time.monotonic()
    with pytest.raises(grpc.RpcError) as held:
        list(_post(s, a, 2, 0.3))  # round 1 stays open past the wait
    assert time.monotonic() - t0 >= 0.3
    assert held.value.code() == grpc.StatusCode.ABORTED
    assert _reason(held.value) == "round_not_open"
    assert s.rejected("round_not_open") == 0  # an answer, not a refusal
    with pytest.raises(grpc.RpcError) as asked:  # the same request, not posted ahead
        list(_post(s, a, 2, 0.0))
    assert asked.value.code() == grpc.StatusCode.ABORTED
    assert _reason(asked.value) == "round_not_open"
    assert s.rejected("round_not_open") == 1


def test_a_download_posted_ahead_needs_a_live_session(make_server) -> None:  # type: ignore[no-untyped-def]
    s, a, _ = two_sites_in_round(make_server)
    a.token = "not-the-token"
    with pytest.raises(grpc.RpcError) as err:
        list(_post(s, a, 2, 20.0))
    assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED  # refused before any wait
