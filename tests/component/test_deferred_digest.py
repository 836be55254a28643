"""A delta upload whose open carries no digest (the site casts the delta while it sends
it): the trailer's digest is the stream's, and every check a digest-first upload gets
still holds."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from dvla.common.tensors import f32_to_bf16_bits
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import WireSite, initial, manifest, two_sites_in_round


def _code(fn) -> tuple[grpc.StatusCode, str]:  # type: ignore[no-untyped-def]
    with pytest.raises(grpc.RpcError) as e:
        fn()
    return e.value.code(), e.value.details()


def _no_digest(site: WireSite, bits: bytes, **kw: object) -> list[pb.UploadRequest]:
    msgs = site.messages(bits, round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2, **kw)  # type: ignore[arg-type]
    msgs[0].open.stream.sha256 = b""
    return msgs


def test_a_delta_opened_without_its_digest_commits_under_the_trailers(make_server) -> None:  # type: ignore[no-untyped-def]
    s, a, b = two_sites_in_round(make_server)
    bits = a.delta_bits(0.5)
    assert a.upload(_no_digest(a, bits)).committed
    # The record holds the trailer's digest: a replay that names it is recognised. One
    # that names none cannot be told from a second update, and is refused as one.
    again = a.upload(a.messages(bits, round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2))
    assert again.committed and again.duplicate
    code, msg = _code(lambda: a.upload(_no_digest(a, bits)))
    assert code == grpc.StatusCode.ALREADY_EXISTS and "one update per site per round" in msg
    assert b.upload(_no_digest(b, b.delta_bits(0.5))).committed
    assert a.wait(after=1).plan.round == 2
    np.testing.assert_allclose(s.fed.master, initial() + 0.5, rtol=0, atol=1e-6)


@pytest.mark.parametrize("case", ["bad_digest", "nonfinite"])
def test_the_trailer_still_decides_and_bad_values_are_still_caught(make_server, case) -> None:  # type: ignore[no-untyped-def]
    s, a, _ = two_sites_in_round(make_server)
    before = s.fed.master.copy()
    if case == "bad_digest":
        msgs = _no_digest(a, a.delta_bits())
        msgs[-1].trailer.sha256 = b"\0" * 32
        want = grpc.StatusCode.DATA_LOSS
    else:
        v = np.full(manifest().numel, 0.01, np.float32)
        v[5] = np.inf
        msgs = _no_digest(a, f32_to_bf16_bits(v).tobytes())
        want = grpc.StatusCode.INVALID_ARGUMENT
    code, _ = _code(lambda: a.upload(msgs))
    assert code == want and s.rejected(case) == 1
    assert "site-a" not in s.fed.uploaded(1)
    assert np.array_equal(s.fed.master, before)
    assert a.upload(_no_digest(a, a.delta_bits())).committed  # the bad one was dropped


def test_an_initial_upload_must_name_its_digest(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server()
    a = WireSite(s, "site-a")
    a.register()
    assert a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
    msgs = a.messages(initial().tobytes(), round=0, kind=pb.PAYLOAD_KIND_INITIAL, itemsize=4)
    msgs[0].open.stream.sha256 = b""
    code, msg = _code(lambda: a.upload(msgs))  # it is checked against the registration
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "initial digest" in msg
    assert s.rejected("initial_mismatch") == 1


def test_an_upload_without_digest_resumes_or_starts_over(make_server) -> None:  # type: ignore[no-untyped-def]
    _, a, _ = two_sites_in_round(make_server)
    bits = a.delta_bits()
    first = a.upload(_no_digest(a, bits)[:4])  # open + 3 chunks, no trailer
    assert not first.committed and first.committed_chunks == 3
    assert a.wait(max_wait=0).plan.upload_committed_chunks == 3
    # From chunk 0 without a digest: a new stream, which replaces the unfinished one.
    again = a.upload(_no_digest(a, bits)[:3])
    assert not again.committed and again.committed_chunks == 2
    done = a.upload(_no_digest(a, bits, start_seq=2))  # the rest, resumed
    assert done.committed
