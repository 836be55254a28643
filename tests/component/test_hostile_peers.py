"""Hostile peers against an in-process server (issue 13): they cannot define the scope,
hold the handlers, read what is not theirs, or get a long echo back. Each of these passed
on the server before the change only as an attack: the first registrant seeded the scope,
idle streams held the workers, any registered site could download, a 100 kB id came back
as a gRPC metadata error."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import grpc
import numpy as np
import pytest

from dvla.common.chunkwire import federation_stub
from dvla.common.tensors import Manifest, TensorSpec
from dvla.server.scope import ExpectedScope
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import WireSite, base_config, manifest, two_sites_in_round

C = grpc.StatusCode


def _refusal(fn) -> tuple[grpc.StatusCode, str]:  # type: ignore[no-untyped-def]
    with pytest.raises(grpc.RpcError) as err:
        fn()
    return err.value.code(), err.value.details() or ""


def test_the_first_registrant_cannot_define_the_scope(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server()
    evil = WireSite(s, "evil")
    specs = list(manifest().tensors)
    specs[1] = TensorSpec("t001", (65,), "float32")
    for shape in [(10**6, 10**6), (2**62, 2**62), (-1,)]:  # Manifest() skips the client's check
        bad = Manifest((TensorSpec("t000", shape, "float32"), manifest().tensors[1]))
        code, msg = _refusal(lambda bad=bad: evil.register(m=bad))
        assert code == C.INVALID_ARGUMENT, msg
    code, msg = _refusal(
        lambda: evil.register(m=Manifest.of([TensorSpec("w", (10**5,) * 2, "float32")]))
    )
    assert code == C.FAILED_PRECONDITION and "lists 1 tensors, the experiment's 2" in msg
    m = Manifest.of([TensorSpec("t000", (10**5,) * 2, "float32"), manifest().tensors[1]])
    code, msg = _refusal(lambda: evil.register(m=m))
    assert code == C.FAILED_PRECONDITION and "is not the experiment's" in msg
    code, _ = _refusal(lambda: evil.register(m=Manifest.of(specs)))
    assert code == C.FAILED_PRECONDITION
    code, msg = _refusal(lambda: evil.register(init=np.zeros(manifest().numel, np.float32)))
    assert code == C.FAILED_PRECONDITION and "different initial weights" in msg
    assert s.rejected("bad_manifest") == 3
    assert s.rejected("manifest_mismatch") == 3 and s.rejected("initial_mismatch") == 1
    # Refused registrations changed nothing: an honest site seeds the federation.
    assert not s.fed.sites.sites and s.fed.bootstrap_site is None
    assert WireSite(s, "site-a").register().upload_initial


def test_a_named_bootstrap_site_seeds_and_others_wait(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server(scope=ExpectedScope("bootstrap-site", bootstrap_site="site-a"))
    b = WireSite(s, "site-b")
    code, msg = _refusal(b.register)
    assert code == C.UNAVAILABLE and "bootstrap site 'site-a'" in msg  # retryable
    assert not s.fed.sites.sites
    a = WireSite(s, "site-a")
    assert a.register().upload_initial
    assert not b.register().upload_initial
    assert a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
    assert a.upload_initial().committed


def test_the_initial_upload_must_be_what_its_site_registered(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server()
    a = WireSite(s, "site-a")
    a.register()
    a.wait()
    other = np.zeros(manifest().numel, np.float32).tobytes()
    code, msg = _refusal(
        lambda: a.upload(a.messages(other, round=0, kind=pb.PAYLOAD_KIND_INITIAL, itemsize=4))
    )
    assert code == C.FAILED_PRECONDITION and "registered with" in msg
    assert s.fed.master is None
    assert a.upload_initial().committed


def test_idle_upload_streams_are_cut_off_and_the_round_goes_on(make_server) -> None:  # type: ignore[no-untyped-def]
    cfg = base_config()
    cfg["server"] = {"done_grace_s": 0, "stream_first_message_s": 0.5, "stream_stall_s": 1.0}
    s = make_server(cfg)
    hold = threading.Event()

    def silent() -> Iterator[pb.UploadRequest]:
        hold.wait(60)
        yield from ()

    # 40 streams that never send a message, each on a connection of its own: more than
    # the server's 16 worker threads.
    channels = [
        grpc.insecure_channel(s.address, options=[("dvla.test.connection", i)]) for i in range(40)
    ]
    idle = [federation_stub(c).Upload.future(silent(), timeout=60) for c in channels]
    try:
        s2, a, b = two_sites_in_round(lambda: s)
        assert a.upload_delta(1).committed and b.upload_delta(1).committed
        assert a.wait(after=1, max_wait=20).plan.round == 2  # round 1 closed and checkpointed
        codes = {f.exception(timeout=30).code() for f in idle}  # type: ignore[union-attr]
    finally:
        hold.set()
        for c in channels:
            c.close()
    assert codes == {C.CANCELLED}
    # Most are cut by the watchdog; a stream still queued for a worker may be cancelled
    # before its handler runs, and is then never counted.
    assert 30 <= s.rejected("stream_first_message_timeout") <= 40
    assert s.rejected("malformed") == 0
    assert s2.fed.completed >= 1


def test_one_upload_stream_per_site(make_server) -> None:  # type: ignore[no-untyped-def]
    s, a, _ = two_sites_in_round(make_server)
    msgs = a.messages(a.delta_bits(0.01), round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2)
    gate, opened = threading.Event(), threading.Event()

    def held() -> Iterator[pb.UploadRequest]:
        yield msgs[0]
        opened.set()
        gate.wait(30)
        yield from msgs[1:]

    first = s.stub.Upload.future(held(), timeout=30)
    assert opened.wait(10)
    try:
        code, msg = _refusal(lambda: a.upload_delta(1, 0.02))
        assert code == C.ABORTED and "another upload stream" in msg
    finally:
        gate.set()
    assert first.result().committed
    assert s.rejected("concurrent_stream") == 1


def test_a_site_downloads_only_a_round_it_is_sampled_for(make_server) -> None:  # type: ignore[no-untyped-def]
    s, _, _ = two_sites_in_round(make_server)
    late = WireSite(s, "site-c")
    late.register()  # registered after round 1 opened: not sampled for it
    code, msg = _refusal(
        lambda: list(
            s.stub.Download(
                pb.DownloadRequest(site_id="site-c", session_token=late.token, round=1),
                timeout=10,
            )
        )
    )
    assert code == C.PERMISSION_DENIED and "not sampled for round 1" in msg
    assert s.rejected("not_selected") == 1


@pytest.mark.parametrize("site_id", ["x" * 100_000, "site-a\n", "site-a\x00"])
def test_bad_site_ids_get_a_short_exact_refusal(make_server, site_id: str) -> None:  # type: ignore[no-untyped-def]
    s = make_server()
    code, msg = _refusal(lambda: WireSite(s, site_id).register())
    assert code == C.INVALID_ARGUMENT and "is not valid" in msg and len(msg) < 300
    assert s.rejected("bad_site_id") == 1
    code, _ = _refusal(lambda: WireSite(s, site_id).wait())  # every RPC checks it first
    assert code == C.INVALID_ARGUMENT
