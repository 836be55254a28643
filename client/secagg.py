"""Secure aggregation at the site: its key, its masked stream, its shares and its reveals.

A site of an experiment with ``privacy.secure_aggregation`` keeps one long-term X25519 key
(``STATE/secagg/x25519.key``, 0600) and registers its public half. For each round the
plan's roster (checked: its context must be the one the site computes) fixes the
site's weight, the fixed-point scale and its peers. The site then uploads, instead of
its bf16 delta, ``round(w x delta x scale) + PRG(b) + sum_v +-PRG(s_v)`` mod 2^32 per
element (``common/secagg.py``), cut into the masked stream's records, with the Shamir
shares of its self-mask seed ``b`` encrypted to each peer and commitments to the
shares, to ``b`` and to each pairwise seed (``SecAggDealt``). Everything is derived from
the key and the round's context, so a restarted site remakes the same bytes and
commitments.

At unmasking the server asks for the site's share of each input's ``b`` and its
pairwise seed with each dropped site. For any one peer a site reveals one or the other,
never both (with both, the server could take every mask off that peer's input): what
it revealed is kept in ``STATE/secagg/reveals-R.json``, and a request for the other is
refused.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common import secagg as sa
from dvla.common.atomic import write_json_atomic
from dvla.common.secagg_round import Roster, pair_label, self_label
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits
from dvla.v1 import federation_pb2 as pb

log = structlog.get_logger("dvla.client")


# Test-only fault injection (as server/checkpoint.py's): DVLA_FAULT_SECAGG=stop makes a
# site stop itself (SIGSTOP) the first time it is asked to unmask, after its masked input
# is in, so a test can look at the server's spools and then kill it for real (or let it
# go on); =lie makes it reveal a wrong share. Never set it outside tests.
FAULT_ENV = "DVLA_FAULT_SECAGG"


def fault() -> str:
    return os.environ.get(FAULT_ENV, "")


class SecAggRefused(ValueError):
    """What the server sent or asked cannot be used or must not be answered."""


class SiteSecAgg:
    """One site's secure-aggregation state: its key and what it revealed."""

    def __init__(self, site_id: str, state_dir: Path, config_hash: str) -> None:
        self.site_id = site_id
        self.dir = state_dir / "secagg"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.keys = sa.SiteKeys.load_or_create(self.dir / "x25519.key")
        self.config_hash = config_hash
        self._rounds: dict[int, MaskedRound] = {}

    def public_key(self) -> bytes:
        return self.keys.public_bytes()

    def round(self, plan: pb.RoundPlan) -> MaskedRound:
        """The masking of ``plan``'s round (SecAggRefused: a roster not to mask under)."""
        got = self._rounds.get(plan.round)
        if got is not None:
            return got
        try:
            roster = Roster.from_pb(self.config_hash, plan.round, plan.secagg)
            roster.index(self.site_id)
            if roster.key(self.site_id) != self.public_key():
                raise ValueError("the roster gives this site another public key than its own")
        except (ValueError, sa.SecAggError) as err:
            raise SecAggRefused(f"round {plan.round}'s secure-aggregation roster: {err}") from None
        write_json_atomic(self.dir / f"roster-{plan.round}.json", roster.to_json())
        for old in (*self.dir.glob("roster-*.json"), *self.dir.glob("reveals-*.json")):
            number = old.stem.rpartition("-")[2]
            if number.isdigit() and int(number) < plan.round - 1:
                old.unlink(missing_ok=True)  # a round before last: nothing asks of it now
        self._rounds = {plan.round: MaskedRound(self, roster)}
        return self._rounds[plan.round]

    def _roster(self, round: int) -> Roster:
        got = self._rounds.get(round)
        if got is not None:
            return got.roster
        try:
            return Roster.from_json(
                self.config_hash, json.loads((self.dir / f"roster-{round}.json").read_text())
            )
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SecAggRefused(
                f"asked to unmask round {round}, whose roster this site never masked under ({err})"
            ) from None

    def answer(self, req: pb.UnmaskRequest) -> pb.UnmaskReply:
        """What this site reveals for ``req`` (SecAggRefused: a request it must refuse)."""
        roster = self._roster(req.round)
        me = self.site_id
        inputs, dropped = list(req.inputs), list(req.dropped)
        known = set(roster.site_ids)
        if (
            not set(inputs) <= known
            or not set(dropped) <= known
            or set(inputs) & set(dropped)
            or me not in inputs
            or len(set(inputs)) != len(inputs)
            or len(req.dealt) != len(inputs)
        ):
            raise SecAggRefused(
                f"round {req.round}'s unmask request names inputs {inputs[:8]} and dropped "
                f"{dropped[:8]}: not a split of the roster with this site an input"
            )
        log_path = self.dir / f"reveals-{req.round}.json"
        try:
            done = json.loads(log_path.read_text())
        except (OSError, ValueError):
            done = {"shares": [], "seeds": []}
        both = (set(inputs) & set(done["seeds"])) | (set(dropped) & set(done["shares"]))
        if both:
            raise SecAggRefused(
                f"round {req.round}: asked for both the self-mask share and the pairwise seed "
                f"of {sorted(both)}; revealing both would unmask their input alone"
            )
        # Kept before anything is revealed: a crash after the reply still remembers it.
        write_json_atomic(
            log_path,
            {
                "shares": sorted(set(done["shares"]) | set(inputs)),
                "seeds": sorted(set(done["seeds"]) | set(dropped)),
            },
        )
        x = roster.index(me) + 1
        shares = []
        for dealer, blob in zip(inputs, req.dealt, strict=True):
            key = self.keys.share_key(roster.key(dealer), roster.context) if dealer != me else None
            try:
                if key is None:
                    share = self._own_share(roster)
                else:
                    share = sa.decrypt_share(key, roster.context, dealer, me, x, bytes(blob))
            except sa.SecAggError as err:
                raise SecAggRefused(f"the share {dealer!r} dealt this site: {err}") from None
            shares.append(pb.RevealedShare(dealer=dealer, x=share.x, y=share.y))
        seeds = [
            pb.RevealedSeed(peer=d, seed=self.keys.pair_seed(roster.key(d), roster.context))
            for d in dropped
        ]
        return pb.UnmaskReply(site_id=me, round=req.round, shares=shares, seeds=seeds)

    def _own_share(self, roster: Roster) -> sa.Share:
        return self._shares(roster)[roster.index(self.site_id)]

    def _shares(self, roster: Roster) -> list[sa.Share]:
        secret = self.keys.self_seed(roster.context)
        n = len(roster.site_ids)
        return sa.split(secret, n, roster.threshold, self.keys.dealing_seed(roster.context))


class MaskedRound:
    """One round's masking at the site."""

    def __init__(self, owner: SiteSecAgg, roster: Roster) -> None:
        self.owner = owner
        self.roster = roster
        me = owner.site_id
        keys = owner.keys
        self.weight = roster.weight(me)
        self.self_seed = keys.self_seed(roster.context)
        self.peers = [
            (keys.pair_seed(k, roster.context), sa.pair_sign(me, s))
            for s, k in zip(roster.site_ids, roster.public_keys, strict=True)
            if s != me
        ]
        self.clipped = 0

    def chunk(self, stream: Any, seq: int, chunk_size: int) -> memoryview:
        """Chunk ``seq`` of the masked stream (whole records of the masked codec): the
        delta's float32 elements, through the privacy stage if any, masked. A fresh
        buffer: called from encoder threads, on disjoint elements."""
        from dvla.common.masked_codec import MASKED

        n_rec, start, stop = MASKED.chunk_span(seq, chunk_size, stream.numel)
        n = n_rec * MASKED.block
        x = np.zeros(n, dtype=np.float32)
        for name, a, b, at in stream.pieces(start, stop):
            x[at : at + b - a] = stream.backend.read_delta(name, a, b)
        stage = getattr(stream, "delta_stage", None)
        if stage is not None:  # DP's clip (and noise share): encoded as it is, exactly
            stage(x[: stop - start], start)
        else:
            # The update is the bf16 delta a site sends in the clear, whatever carries
            # it: masked, it sums to what plain FedAvg folds, within the fixed point's step.
            x = bf16_bits_to_f32(f32_to_bf16_bits(x))
        out = np.empty(n, dtype=np.uint32)
        self.clipped += sa.mask_block(
            x, start, self.roster.fp, self.weight, self.self_seed, self.peers, out
        )
        return memoryview(out).cast("B")

    def dealt(self) -> pb.SecAggDealt:
        """The shares and commitments this site uploads with its masked input."""
        r, me, keys = self.roster, self.owner.site_id, self.owner.keys
        shares = self.owner._shares(r)
        encrypted, commitments, pairs = [], [], []
        for s, k, share in zip(r.site_ids, r.public_keys, shares, strict=True):
            commitments.append(sa.commit(r.context, me, share))
            if s == me:
                # Its own share: it reveals it itself (not encrypted to anyone); the slot
                # holds a same-sized blob under a key of its own.
                own = keys.self_seed(r.context + b"own-share-slot")
                encrypted.append(sa.encrypt_share(own, r.context, me, me, share))
                pairs.append(b"")
            else:
                key = keys.share_key(k, r.context)
                encrypted.append(sa.encrypt_share(key, r.context, me, s, share))
                pairs.append(
                    sa.commit_secret(r.context, pair_label(me, s), keys.pair_seed(k, r.context))
                )
        return pb.SecAggDealt(
            encrypted_shares=encrypted,
            share_commitments=commitments,
            seed_commitment=sa.commit_secret(r.context, self_label(me), self.self_seed),
            pair_commitments=pairs,
        )
