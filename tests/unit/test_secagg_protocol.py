"""The secure-aggregation round end to end in one process: the sites' masking, dealing
and reveals (client/secagg.py), the server's checks, reconstruction and fold
(server/secagg.py), over real spool files; and the experiment refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dvla.client.secagg import SecAggRefused, SiteSecAgg
from dvla.common.config import ConfigError, experiment_model
from dvla.common.masked_codec import MASKED
from dvla.common.secagg_round import Roster, check_dealt
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits
from dvla.server.secagg import SecAggLie, UnmaskFailed, Unmasking, fold_masked
from dvla.server.strategies.fedavg import FedAvg
from dvla.v1 import federation_pb2 as pb

NUMEL = 70_000  # past one 64 Ki fold block, not a whole number of records
CHUNK = 16_384
HASH = "c0ffee"


class _Stream:
    """What MaskedRound.chunk reads: the flat scope's float32 delta."""

    def __init__(self, delta: np.ndarray) -> None:
        self.numel = delta.size
        self.delta = delta
        self.backend = self
        self.delta_stage = None

    def pieces(self, start: int, stop: int):  # type: ignore[no-untyped-def]
        yield "t", start, stop, 0

    def read_delta(self, name: str, a: int, b: int) -> np.ndarray:
        return self.delta[a:b]


class Round:
    def __init__(self, tmp: Path, n: int = 3, threshold: int | None = None) -> None:
        rng = np.random.default_rng(7)
        self.ids = [f"site-{i}" for i in range(n)]
        self.sites = {s: SiteSecAgg(s, tmp / s, HASH) for s in self.ids}
        counts = {s: float(10 + 5 * i) for i, s in enumerate(self.ids)}
        total = sum(counts.values())
        self.weights = {s: c / total for s, c in counts.items()}
        peers = {s: (x.public_key(), self.weights[s]) for s, x in self.sites.items()}
        self.roster = Roster.make(HASH, 1, peers, threshold, max_abs=1.0)
        self.plan = pb.RoundPlan(round=1, secagg=self.roster.to_pb())
        self.deltas = {s: rng.normal(0, 0.05, NUMEL).astype(np.float32) for s in self.ids}
        self.tmp = tmp
        self.paths: dict[str, Path] = {}
        self.dealt: dict[str, pb.SecAggDealt] = {}

    def upload(self, s: str) -> None:
        m = self.sites[s].round(self.plan)
        stream = _Stream(self.deltas[s])
        chunks = MASKED.records(NUMEL) * MASKED.record_bytes
        n_chunks = -(-chunks // CHUNK)
        path = self.tmp / f"{s}.masked"
        path.write_bytes(b"".join(bytes(m.chunk(stream, q, CHUNK)) for q in range(n_chunks)))
        assert path.stat().st_size == MASKED.stream_bytes(NUMEL)
        dealt = m.dealt()
        check_dealt(self.roster, s, dealt)
        self.paths[s], self.dealt[s] = path, dealt

    def unmasking(self, inputs: list[str]) -> Unmasking:
        return Unmasking(self.roster, sorted(inputs), {s: self.dealt[s] for s in inputs}, 0.0)

    def answer(self, u: Unmasking, s: str) -> None:
        req = u.request_for(s)
        assert req is not None
        u.accept(s, self.sites[s].answer(req))

    def fold(self, u: Unmasking) -> np.ndarray:
        seeds, corrections = u.result()
        master = np.zeros(NUMEL, np.float32)
        fold_masked(
            master,
            [self.paths[s] for s in u.inputs],
            [self.weights[s] for s in u.inputs],
            self.roster.fp,
            seeds,
            corrections,
            FedAvg(),
            {},
            1,
        )
        return master

    def plain(self, inputs: list[str]) -> np.ndarray:
        total = sum(self.weights[s] for s in inputs)
        out = np.zeros(NUMEL, np.float64)
        for s in inputs:
            bf16 = bf16_bits_to_f32(f32_to_bf16_bits(self.deltas[s]))
            out += self.weights[s] / total * bf16
        return out

    def bound(self, inputs: list[str]) -> float:
        total = sum(self.weights[s] for s in inputs)
        return len(inputs) * self.roster.fp.step / 2 / total + 1e-7


def test_the_unmasked_mean_is_fedavg_within_the_step(tmp_path: Path) -> None:
    r = Round(tmp_path)
    for s in r.ids:
        r.upload(s)
    u = r.unmasking(r.ids)
    for s in r.ids:
        r.answer(u, s)
    got = r.fold(u)
    assert np.abs(got - r.plain(r.ids)).max() <= r.bound(r.ids)
    # One masked input alone is noise: it does not decode to its site's update.
    one = np.fromfile(r.paths["site-0"], np.uint32)[:NUMEL].view(np.int32)
    enc = np.rint(r.deltas["site-0"] * r.weights["site-0"] * r.roster.fp.scale)
    assert abs(np.corrcoef(one.astype(np.float64), enc)[0, 1]) < 0.05


def test_a_site_that_dies_after_uploading_is_unmasked_by_the_others(tmp_path: Path) -> None:
    r = Round(tmp_path)  # threshold 2 of 3
    for s in r.ids:
        r.upload(s)
    u = r.unmasking(r.ids)
    for s in r.ids[:2]:
        r.answer(u, s)
    assert u.pending() == ["site-2"]
    got = r.fold(u)
    assert np.abs(got - r.plain(r.ids)).max() <= r.bound(r.ids)


def test_a_site_that_never_uploads_is_masked_around(tmp_path: Path) -> None:
    r = Round(tmp_path)
    for s in r.ids[:2]:
        r.upload(s)
    u = r.unmasking(r.ids[:2])
    assert u.dropped == ["site-2"]
    for s in r.ids[:2]:
        req = u.request_for(s)
        assert req is not None and list(req.dropped) == ["site-2"]
        r.answer(u, s)
    got = r.fold(u)
    assert np.abs(got - r.plain(r.ids[:2])).max() <= r.bound(r.ids[:2])


def test_too_few_answers_or_a_lost_pair_fail_the_round(tmp_path: Path) -> None:
    r = Round(tmp_path)
    for s in r.ids:
        r.upload(s)
    u = r.unmasking(r.ids)
    r.answer(u, "site-0")
    with pytest.raises(UnmaskFailed) as err:
        u.result()
    assert err.value.reason == "secagg_threshold"
    r2 = Round(tmp_path / "b", n=4, threshold=2)
    for s in r2.ids[:3]:
        r2.upload(s)
    u2 = r2.unmasking(r2.ids[:3])  # site-3 dropped; site-2 uploaded, then went silent
    r2.answer(u2, "site-0")
    r2.answer(u2, "site-1")
    with pytest.raises(UnmaskFailed) as err:
        u2.result()
    assert err.value.reason == "secagg_pair_lost"


def test_a_lying_reveal_is_caught_by_its_commitment(tmp_path: Path) -> None:
    r = Round(tmp_path)
    r.upload("site-0")
    r.upload("site-1")
    u = r.unmasking(["site-0", "site-1"])
    req = u.request_for("site-1")
    assert req is not None
    reply = r.sites["site-1"].answer(req)
    bad = pb.UnmaskReply()
    bad.CopyFrom(reply)
    y = bytearray(bad.shares[0].y)
    y[-1] ^= 1
    bad.shares[0].y = bytes(y)
    with pytest.raises(SecAggLie, match="commitment does not match"):
        u.accept("site-1", bad)
    bad.CopyFrom(reply)
    bad.seeds[0].seed = bytes(32)
    with pytest.raises(SecAggLie, match="pairwise seed"):
        u.accept("site-1", bad)
    bad.CopyFrom(reply)
    del bad.shares[1]
    with pytest.raises(SecAggLie, match="one share of each"):
        u.accept("site-1", bad)
    assert u.answered == set()
    u.accept("site-1", reply)  # the honest reply is still taken
    assert u.answered == {"site-1"}


def test_a_site_reveals_a_peer_s_share_or_its_seed_never_both(tmp_path: Path) -> None:
    r = Round(tmp_path)
    for s in r.ids:
        r.upload(s)
    req = r.unmasking(r.ids).request_for("site-0")
    assert req is not None
    r.sites["site-0"].answer(req)  # shares of all three
    other = pb.UnmaskRequest(round=1, inputs=["site-0", "site-1"], dropped=["site-2"])
    other.dealt.extend(req.dealt[:2])
    with pytest.raises(SecAggRefused, match="both the self-mask share and the pairwise seed"):
        r.sites["site-0"].answer(other)


def test_a_site_refuses_a_roster_it_cannot_trust(tmp_path: Path) -> None:
    r = Round(tmp_path)
    msg = r.roster.to_pb()
    msg.peers[1].weight = msg.peers[1].weight / 2  # the context no longer matches
    with pytest.raises(SecAggRefused, match="context"):
        r.sites["site-0"].round(pb.RoundPlan(round=1, secagg=msg))
    other = SiteSecAgg("site-0", tmp_path / "other", HASH)  # another key for site-0
    with pytest.raises(SecAggRefused, match="another public key"):
        other.round(r.plan)
    with pytest.raises(SecAggRefused, match="context"):  # an old round's roster replayed
        SiteSecAgg("site-0", tmp_path / "site-0", HASH).round(
            pb.RoundPlan(round=2, secagg=r.roster.to_pb())
        )


BASE = {"name": "x", "backend": {"name": "numpy"}, "data": {"partitioning": {"num_clients": 3}}}


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ({"fl": {"strategy": {"name": "median"}}}, "reads every site's update"),
        ({"transfer": {"delta_codec": {"name": "int8"}}}, "cannot carry secure aggregation"),
        ({"fl": {"max_update_norm": 3.0}}, "never sees under privacy.secure_aggregation"),
        ({"fl": {"fraction_fit": 0.3, "min_sites": 1}}, "hides nothing"),
        ({"privacy": {"secure_aggregation": {"threshold": 4}}}, "exceeds the 3 sites"),
    ],
)
def test_secure_aggregation_refuses_what_needs_single_updates(
    extra: dict[str, object], match: str
) -> None:
    cfg: dict[str, object] = {**BASE, "privacy": {"secure_aggregation": {}}}
    for k, v in extra.items():
        cfg[k] = {**cfg.get(k, {}), **v} if isinstance(v, dict) else v  # type: ignore[dict-item]
    with pytest.raises((ConfigError, ValueError), match=match):
        experiment_model().model_validate(cfg)


def test_secure_aggregation_off_leaves_the_hash_and_the_stream() -> None:
    model = experiment_model()
    plain = model.model_validate(BASE)
    assert "privacy" not in plain.model_dump()
    assert plain.transfer.codec("delta") is None
    masked = model.model_validate({**BASE, "privacy": {"secure_aggregation": {}}})
    assert masked.transfer.codec("delta") is MASKED
    assert masked.config_hash() != plain.config_hash()
