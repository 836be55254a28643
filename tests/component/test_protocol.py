"""The service on an in-process server, driven by a site that speaks the real protocol."""

from __future__ import annotations

import dataclasses

import grpc
import numpy as np
import pytest

from dvla.client.backend import TrainPlan
from dvla.common.tensors import Manifest, TensorSpec
from dvla.common.wire import round_config_from_pb
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import (
    WireSite,
    base_config,
    initial,
    manifest,
    pinned_scope,
    two_sites_in_round,
)


def _code(fn) -> tuple[grpc.StatusCode, str]:  # type: ignore[no-untyped-def]
    with pytest.raises(grpc.RpcError) as e:
        fn()
    return e.value.code(), e.value.details()


def test_manifest_mismatch_is_refused_naming_the_tensor(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server()
    WireSite(s, "a").register()
    bad = Manifest.of([manifest().tensors[0], TensorSpec("t001", (17,), "float32")])
    code, msg = _code(lambda: WireSite(s, "b").register(m=bad))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert "'t001' shape [64]" in msg and "'t001' shape [17]" in msg
    assert s.rejected("manifest_mismatch") == 1


def test_a_site_registers_before_the_bootstrap_site_has_seeded_a_known_scope(make_server) -> None:  # type: ignore[no-untyped-def]
    # The scope is pinned and only site-0 may seed it: site-1, first to register, is let
    # in and told the upload format (the server asserted here: no scope seeded yet).
    scope = dataclasses.replace(pinned_scope(), bootstrap_site="site-0")
    server = make_server(scope=scope)
    late = WireSite(server, "site-1").register()
    assert not late.upload_initial
    assert late.upload_format.num_chunks == -(-2 * manifest().numel // 4096)
    assert WireSite(server, "site-0").register().upload_initial


def test_site_with_other_initial_weights_is_refused(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server()
    WireSite(s, "a").register()
    code, msg = _code(lambda: WireSite(s, "b").register(init=initial() + 1))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert "different initial weights" in msg
    assert s.rejected("initial_mismatch") == 1


def test_a_site_with_another_plugin_version_is_refused(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server()
    ours = [pb.PluginVersion(**p) for p in s.fed.plugins]
    assert {p.kind for p in ours} == {"strategy", "policy", "codec"}
    other = [pb.PluginVersion(kind=p.kind, name=p.name, distribution=p.distribution,
                              version="0.0.1" if p.kind == "strategy" else p.version)
             for p in ours]  # fmt: skip
    code, msg = _code(lambda: WireSite(s, "a").register(plugins=other))
    assert code == grpc.StatusCode.FAILED_PRECONDITION
    assert "strategy 'fedavg' is decent-vla 0.0.1; the server runs decent-vla" in msg
    assert s.rejected("plugin_version") == 1
    assert WireSite(s, "a").register(plugins=ours).session_token  # the same versions: in


def test_fedprox_refuses_a_backend_without_the_proximal_term(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server(base_config(strategy={"name": "fedprox", "mu": 0.01}))
    code, msg = _code(lambda: WireSite(s, "a").register(proximal=False))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "proximal term" in msg
    a = WireSite(s, "b")
    a.register()
    a.upload_initial() if a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL else None


def test_round_plan_carries_mu_for_fedprox(make_server) -> None:  # type: ignore[no-untyped-def]
    s = make_server(base_config(strategy={"name": "fedprox", "mu": 0.25}))
    a, b = WireSite(s, "a"), WireSite(s, "b")
    a.register()
    b.register()
    assert a.wait().action == pb.ROUND_ACTION_UPLOAD_INITIAL
    a.upload_initial()
    w = a.wait()
    assert w.action == pb.ROUND_ACTION_TRAIN
    assert round_config_from_pb(w.plan) == {"proximal_mu": 0.25}
    assert w.plan.proximal_mu == 0.25  # the deprecated field, for sites of the last version
    # A plan of a server of the previous version: mu in the old field alone.
    assert round_config_from_pb(pb.RoundPlan(round=1, proximal_mu=0.25)) == {"proximal_mu": 0.25}


def test_a_site_refuses_a_configuration_key_it_does_not_know() -> None:
    plan = pb.RoundPlan(round=1, config={"server_momentum": pb.ConfigValue(double_value=0.9)})
    with pytest.raises(ValueError, match=r"'server_momentum' is unknown.*\['proximal_mu'\]"):
        round_config_from_pb(plan)
    with pytest.raises(ValueError, match="want a float"):
        TrainPlan(1, 1, {"proximal_mu": "0.1"})


def test_round_aggregates_uploads_and_replays_count_once(make_server) -> None:  # type: ignore[no-untyped-def]
    s, a, b = two_sites_in_round(make_server)
    assert a.upload_delta(1, 0.5).committed
    again = a.upload_delta(1, 0.5)
    assert again.committed and again.duplicate
    code, msg = _code(lambda: a.upload_delta(1, 0.25))
    assert code == grpc.StatusCode.ALREADY_EXISTS and "one update per site per round" in msg
    assert b.upload_delta(1, 0.5).committed
    w = a.wait(after=1)
    assert w.action == pb.ROUND_ACTION_TRAIN and w.plan.round == 2
    # Round 2 opens on the folded master; round 1's checkpoint is written beside it.
    assert s.fed.folded == 1
    assert s.fed.wait_checkpointed(1, 30)
    assert s.fed.store.rounds()[-1] == 1
    np.testing.assert_allclose(s.fed.master, initial() + 0.5, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "case,code,reason",
    [
        ("bad_checksum", grpc.StatusCode.DATA_LOSS, "bad_checksum"),
        ("zstd_bomb", grpc.StatusCode.INVALID_ARGUMENT, "decompressed_size"),
        ("oversized_chunk", grpc.StatusCode.RESOURCE_EXHAUSTED, "chunk_too_large"),
        ("out_of_order", grpc.StatusCode.INVALID_ARGUMENT, "chunk_gap"),
        ("nan", grpc.StatusCode.INVALID_ARGUMENT, "nonfinite"),
        ("inf", grpc.StatusCode.INVALID_ARGUMENT, "nonfinite"),
        ("samples_zero", grpc.StatusCode.INVALID_ARGUMENT, "bad_sample_count"),
        ("samples_huge", grpc.StatusCode.INVALID_ARGUMENT, "bad_sample_count"),
        ("metadata", grpc.StatusCode.INVALID_ARGUMENT, "bad_metadata"),
        ("wrong_size", grpc.StatusCode.INVALID_ARGUMENT, "size_mismatch"),
        ("wrong_dtype", grpc.StatusCode.INVALID_ARGUMENT, "wire_dtype"),
        ("future_round", grpc.StatusCode.ABORTED, "round_future"),
        ("closed_round", grpc.StatusCode.FAILED_PRECONDITION, "round_closed"),
        ("no_open", grpc.StatusCode.INVALID_ARGUMENT, "malformed"),
        ("bad_digest", grpc.StatusCode.DATA_LOSS, "bad_digest"),
        ("bad_token", grpc.StatusCode.UNAUTHENTICATED, "unknown_session"),
    ],
)
def test_hostile_uploads_are_refused_and_change_nothing(
    make_server,
    case,
    code,  # type: ignore[no-untyped-def]
    reason,
) -> None:
    import zstandard

    s, a, b = two_sites_in_round(make_server)
    before = s.fed.master.copy()
    bits = a.delta_bits()
    msgs = a.messages(bits, round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2)
    chunk = msgs[1].chunk
    if case == "bad_checksum":
        chunk.raw_xxh3_64 ^= 1
    elif case == "zstd_bomb":
        chunk.frame = zstandard.ZstdCompressor(write_content_size=True).compress(b"\0" * 10**8)
    elif case == "oversized_chunk":
        chunk.frame = b"x" * (2 << 20)
    elif case == "out_of_order":
        msgs[1], msgs[2] = msgs[2], msgs[1]
    elif case in ("nan", "inf"):
        v = np.full(manifest().numel, 0.01, np.float32)
        v[5] = np.nan if case == "nan" else np.inf
        from dvla.common.tensors import f32_to_bf16_bits

        msgs = a.messages(
            f32_to_bf16_bits(v).tobytes(), round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2
        )
    elif case == "samples_zero":
        msgs[0].open.num_samples = 0
    elif case == "samples_huge":
        msgs[0].open.num_samples = 10**18
    elif case == "metadata":
        msgs[0].open.metrics.update({f"m{i}": 1.0 for i in range(100)})
    elif case == "wrong_size":
        msgs = a.messages(bits[:-2], round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2)
    elif case == "wrong_dtype":
        msgs = a.messages(bits + bits, round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=4)
    elif case == "future_round":
        msgs[0].open.round = 7
    elif case == "closed_round":
        msgs[0].open.round = 0
    elif case == "no_open":
        msgs = msgs[1:]
    elif case == "bad_digest":
        msgs[-1].trailer.sha256 = b"\0" * 32
        msgs[0].open.stream.sha256 = b"\0" * 32
    elif case == "bad_token":
        msgs[0].open.session_token = "forged"
    got, _ = _code(lambda: a.upload(msgs))
    assert got == code
    assert s.rejected(reason) == 1
    assert np.array_equal(s.fed.master, before)
    assert "site-a" not in s.fed.uploaded(1)
    # The server keeps serving: the other site and a clean retry both go through.
    assert b.upload_delta(1).committed
    if case != "bad_token":
        assert a.upload_delta(1).committed
    assert s.fed.store.rounds() == [0] or s.fed.completed <= 1


def test_interrupted_upload_resumes_from_the_next_chunk(make_server) -> None:  # type: ignore[no-untyped-def]
    _, a, _ = two_sites_in_round(make_server)
    msgs = a.messages(a.delta_bits(), round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2)
    first = a.upload(msgs[:4])  # open + 3 chunks, then the stream ends without a trailer
    assert not first.committed and first.committed_chunks == 3
    w = a.wait(max_wait=0)
    assert w.plan.upload_committed_chunks == 3
    code, msg = _code(lambda: a.upload(msgs[:1] + msgs[2:]))  # resend from 0: refused
    assert code == grpc.StatusCode.ABORTED and "holds 3" in msg
    rest = a.messages(a.delta_bits(), round=1, kind=pb.PAYLOAD_KIND_DELTA, itemsize=2, start_seq=3)
    done = a.upload(rest)
    assert done.committed
    assert len(rest) - 2 == len(msgs) - 2 - 3  # only the missing chunks were re-sent
