"""One round of secure aggregation, as both ends see it: the roster and its context.

The server draws a round's sites and sends each the roster (``RoundPlan.secagg``): every
drawn site's id, long-term X25519 public key and aggregation weight, the Shamir
threshold and the fixed-point scale. Everything of the round (pairwise seeds, self
seeds, share keys, commitments) is derived under its **context**, a SHA-256 over the
experiment's config hash, the round number and the whole roster, which each site
recomputes itself: a server cannot hand two sites different rosters, or replay an old
round's, without their seeds disagreeing and the sum failing to unmask.

What a site deals with its masked upload (``SecAggDealt``) and what it may reveal at
unmasking are checked here against the roster's sizes, so a hostile peer's message is
refused before any of it is used.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass
from typing import Any

from dvla.common import secagg as sa
from dvla.v1 import federation_pb2 as pb

COMMITMENT_BYTES = 32
MAX_ROSTER = 1024


def default_threshold(num_sites: int) -> int:
    """ceil(2/3 of the round's sites), at least 2 (at most all of them): a third of the
    sites may drop out after uploading and the round still unmasks."""
    return min(num_sites, max(2, math.ceil(2 * num_sites / 3)))


def pair_label(site: str, peer: str) -> str:
    """The dealer label of site's commitment to its pairwise seed with peer."""
    return f"pair:{site}:{peer}"


def self_label(site: str) -> str:
    return f"self:{site}"


@dataclass(frozen=True)
class Roster:
    round: int
    site_ids: tuple[str, ...]  # site-id order
    public_keys: tuple[bytes, ...]
    weights: tuple[float, ...]
    threshold: int
    fp: sa.FixedPoint
    context: bytes

    @classmethod
    def make(
        cls,
        config_hash: str,
        round: int,
        peers: dict[str, tuple[bytes, float]],
        threshold: int | None,
        max_abs: float,
    ) -> Roster:
        ids = tuple(sorted(peers))
        if not 2 <= len(ids) <= MAX_ROSTER:
            raise ValueError(
                f"a secure-aggregation round needs 2 .. {MAX_ROSTER} sites, got {len(ids)}"
            )
        t = default_threshold(len(ids)) if threshold is None else threshold
        if not 2 <= t <= len(ids):
            raise ValueError(f"threshold {t} with {len(ids)} sites; valid: 2 .. {len(ids)}")
        keys = tuple(peers[s][0] for s in ids)
        weights = tuple(float(peers[s][1]) for s in ids)
        fp = sa.FixedPoint.choose(max_abs, len(ids))
        ctx = context(config_hash, round, ids, keys, weights, t, fp)
        return cls(round, ids, keys, weights, t, fp, ctx)

    def index(self, site: str) -> int:
        try:
            return self.site_ids.index(site)
        except ValueError:
            raise ValueError(f"site {site!r} is not in round {self.round}'s roster") from None

    def weight(self, site: str) -> float:
        return self.weights[self.index(site)]

    def key(self, site: str) -> bytes:
        return self.public_keys[self.index(site)]

    def to_pb(self) -> pb.SecAggRound:
        return pb.SecAggRound(
            peers=[
                pb.SecAggPeer(site_id=s, public_key=k, weight=w)
                for s, k, w in zip(self.site_ids, self.public_keys, self.weights, strict=True)
            ],
            threshold=self.threshold,
            scale=self.fp.scale,
            max_abs=self.fp.max_abs,
            context=self.context,
        )

    @classmethod
    def from_pb(cls, config_hash: str, round: int, msg: pb.SecAggRound) -> Roster:
        """The roster a plan carries, checked: its context must be the one this site
        computes from it (else ValueError, naming what differs)."""
        ids = tuple(p.site_id for p in msg.peers)
        if not 2 <= len(ids) <= MAX_ROSTER or list(ids) != sorted(set(ids)):
            raise ValueError(
                f"the round's roster lists {len(ids)} sites, not 2 .. {MAX_ROSTER} distinct "
                "ids in order"
            )
        keys = tuple(bytes(p.public_key) for p in msg.peers)
        if any(len(k) != sa.KEY_BYTES for k in keys):
            raise ValueError("a roster public key is not 32 bytes")
        weights = tuple(float(p.weight) for p in msg.peers)
        if not all(math.isfinite(w) and 0 < w <= 1 for w in weights) or sum(weights) > 1 + 1e-9:
            raise ValueError("the roster's weights must be in (0, 1] and sum to at most 1")
        if not 2 <= msg.threshold <= len(ids):
            raise ValueError(f"the roster's threshold {msg.threshold} is not in 2 .. {len(ids)}")
        fp = sa.FixedPoint.choose(msg.max_abs, len(ids))
        if fp.scale != msg.scale:
            raise ValueError(
                f"the roster's scale {msg.scale} is not the one max_abs {msg.max_abs} and "
                f"{len(ids)} sites give ({fp.scale})"
            )
        ctx = context(config_hash, round, ids, keys, weights, msg.threshold, fp)
        if ctx != bytes(msg.context):
            raise ValueError(
                "the roster's context is not the one this site computes from the experiment, "
                "the round and the roster: refusing to mask under it"
            )
        return cls(round, ids, keys, weights, msg.threshold, fp, ctx)

    def to_json(self) -> dict[str, Any]:
        return {
            "round": self.round,
            "site_ids": list(self.site_ids),
            "public_keys": [k.hex() for k in self.public_keys],
            "weights": list(self.weights),
            "threshold": self.threshold,
            "max_abs": self.fp.max_abs,
            "context": self.context.hex(),
        }

    @classmethod
    def from_json(cls, config_hash: str, d: dict[str, Any]) -> Roster:
        peers = {
            s: (bytes.fromhex(k), float(w))
            for s, k, w in zip(d["site_ids"], d["public_keys"], d["weights"], strict=True)
        }
        r = cls.make(config_hash, int(d["round"]), peers, int(d["threshold"]), float(d["max_abs"]))
        if r.context.hex() != d["context"]:
            raise ValueError("a saved roster whose context does not match it")
        return r


def context(
    config_hash: str,
    round: int,
    ids: tuple[str, ...],
    keys: tuple[bytes, ...],
    weights: tuple[float, ...],
    threshold: int,
    fp: sa.FixedPoint,
) -> bytes:
    h = hashlib.sha256(b"dvla-secagg/context/v1\0")
    h.update(config_hash.encode() + b"\0")
    h.update(struct.pack("<QIId", round, len(ids), threshold, fp.scale))
    for s, k, w in zip(ids, keys, weights, strict=True):
        b = s.encode()
        h.update(struct.pack("<I", len(b)) + b + k + struct.pack("<d", w))
    return h.digest()


def check_dealt(roster: Roster, site: str, dealt: pb.SecAggDealt) -> None:
    """What ``site`` deals with its upload has one entry per roster peer, each of its
    fixed size (ValueError otherwise)."""
    n = len(roster.site_ids)
    me = roster.index(site)
    if len(dealt.encrypted_shares) != n or len(dealt.share_commitments) != n:
        raise ValueError(
            f"the upload deals {len(dealt.encrypted_shares)} shares and "
            f"{len(dealt.share_commitments)} commitments; the round's roster has {n} sites"
        )
    if any(len(b) != sa.SHARE_CIPHERTEXT_BYTES for b in dealt.encrypted_shares):
        raise ValueError(f"an encrypted share is not {sa.SHARE_CIPHERTEXT_BYTES} bytes")
    if any(len(c) != COMMITMENT_BYTES for c in dealt.share_commitments):
        raise ValueError(f"a share commitment is not {COMMITMENT_BYTES} bytes")
    if len(dealt.seed_commitment) != COMMITMENT_BYTES:
        raise ValueError(f"the seed commitment is not {COMMITMENT_BYTES} bytes")
    pairs = list(dealt.pair_commitments)
    if len(pairs) != n or any(
        len(c) != (0 if i == me else COMMITMENT_BYTES) for i, c in enumerate(pairs)
    ):
        raise ValueError(
            f"the upload's pair commitments must be {n}, {COMMITMENT_BYTES} bytes each but "
            "its own (empty)"
        )
