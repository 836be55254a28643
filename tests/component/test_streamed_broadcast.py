"""The next round opens while the server still folds the round before: its broadcast is
served as it is encoded behind the fold (server/broadcast.py, server/coordinator.py), and
that round's checkpoint is written while the next round runs."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

import dvla.server.coordinator as coordinator
from dvla.common.codec import StreamFormat, StreamVerifier, stream_digest
from dvla.common.pipeline import Watermark
from dvla.common.tensors import f32_to_bf16_bits
from dvla.common.wire import format_from_pb
from dvla.server.broadcast import BroadcastFailed, BroadcastImage, build_broadcast
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import initial, two_sites_in_round


def _held_fold(monkeypatch: pytest.MonkeyPatch) -> tuple[threading.Event, threading.Event]:
    """Make the coordinator's fold wait for ``release`` once it has begun (``begun``)."""
    begun, release = threading.Event(), threading.Event()
    real = coordinator.aggregate

    def held(*args: Any, **kw: Any) -> Any:
        begun.set()
        assert release.wait(30), "the test never released the fold"
        return real(*args, **kw)

    monkeypatch.setattr(coordinator, "aggregate", held)
    return begun, release


def test_the_next_round_opens_and_downloads_while_the_fold_runs(
    make_server, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    begun, release = _held_fold(monkeypatch)
    s, a, b = two_sites_in_round(make_server)
    assert a.upload_delta(1, 0.5).committed and b.upload_delta(1, 0.5).committed
    assert begun.wait(30)
    # Round 2 is open before round 1 is folded: its plan cannot name a digest yet.
    w = a.wait(after=1)
    assert w.action == pb.ROUND_ACTION_TRAIN and w.plan.round == 2
    assert w.plan.global_sha256 == b""
    stream = s.stub.Download(
        pb.DownloadRequest(site_id="site-a", session_token=a.token, round=2), timeout=30
    )
    header = next(stream).header
    assert header.sha256 == b""  # nor can the stream's header
    release.set()
    fmt, _ = format_from_pb(header)
    verifier = StreamVerifier(fmt)
    raw = b"".join(
        bytes(verifier.accept(m.chunk.seq, m.chunk.raw_offset_bytes, m.chunk.raw_length_bytes,
                              m.chunk.frame, m.chunk.raw_xxh3_64))
        for m in stream if m.WhichOneof("item") == "chunk"
    )  # fmt: skip
    want = f32_to_bf16_bits(initial() + np.float32(0.5)).tobytes()
    assert raw == want  # the folded master, every chunk final when it was sent
    # The digest came in the trailer (the verifier checked it there) and the plans name
    # it from now on.
    digest = stream_digest(np.frombuffer(want, np.uint8), fmt.chunk_size)
    assert b.wait(after=1).plan.global_sha256 == digest
    # Round 1's checkpoint was written beside round 2, which carries on as usual.
    assert s.fed.wait_checkpointed(1, 30)
    assert s.fed.store.rounds()[-1] == 1
    assert a.upload_delta(2, 0.25).committed and b.upload_delta(2, 0.25).committed
    assert s.fed.wait_checkpointed(2, 30)
    # The fp32 master took both folds (the bf16 broadcast is only what the sites get).
    np.testing.assert_allclose(s.fed.master, initial() + 0.75, rtol=0, atol=1e-6)


def test_a_broadcast_stream_follows_the_encode_and_ends_when_the_build_fails(
    tmp_path,
) -> None:  # type: ignore[no-untyped-def]
    master = np.linspace(-1, 1, 10_000, dtype=np.float32)
    fmt = StreamFormat("zstd_byte_shuffle", 4096, 2, master.size * 2)
    whole = build_broadcast(master, 1, tmp_path / "whole", fmt, level=None)
    # A reader that starts before anything is final gets the same frames as the built one.
    final = Watermark()
    image = BroadcastImage(2, tmp_path / "streamed", fmt, b"", 0)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.extend(c.frame for c in image.chunks()))
    reader.start()
    builder = threading.Thread(
        target=build_broadcast,
        args=(master, 2, image.path, fmt),
        kwargs={"level": None, "final": final, "image": image},
    )
    builder.start()
    for n in range(0, master.size + 1, 1000):
        final.advance(n)
    builder.join(30)
    reader.join(30)
    assert got == [c.frame for c in whole.chunks()]
    assert image.wait_complete() == whole.sha256 and image.wire_bytes == whole.wire_bytes
    # A build that stops part way (its fold failed) ends its readers with an error.
    final = Watermark()
    image = BroadcastImage(3, tmp_path / "failed", fmt, b"", 0)
    raised: list[BaseException] = []

    def build() -> None:
        try:
            build_broadcast(master, 3, image.path, fmt, level=None, final=final, image=image)
        except RuntimeError as err:
            raised.append(err)

    builder = threading.Thread(target=build)
    builder.start()
    final.advance(4096)  # two chunks' worth of elements are final, then the fold fails
    chunks = image.chunks()
    assert next(chunks).seq == 0 and next(chunks).seq == 1
    final.fail()
    with pytest.raises(BroadcastFailed, match="stopped at 4096"):
        next(chunks)
    builder.join(30)
    assert raised, "the build raises what stopped it"
    with pytest.raises(BroadcastFailed):
        image.wait_complete()
