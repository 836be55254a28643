"""Secure aggregation at the server: rosters, unmasking, and the fold of the masked sum.

A round under ``privacy.secure_aggregation`` runs as any other until its uploads are in:
each drawn site got the roster in its plan and uploaded its masked input, with the
Shamir shares of its self-mask seed (encrypted to each peer) and commitments to those
shares, to the seed, and to its pairwise seed with each peer (``SecAggDealt``). Then:

1. **Unmasking.** The inputs are the sites whose upload is in; the dropped, the drawn
   sites whose upload is not. Each input site is asked (``ROUND_ACTION_UNMASK``) for
   its share of every input's self-mask seed and for its pairwise seed with every
   dropped site. Every revealed share is checked against its dealer's commitment and
   every seed against the revealer's own: a site whose reveal does not match is a liar,
   its reveals are dropped, it is refused (reason ``secagg_lie``) and put out of the
   federation. The server waits until every input site answered or is lost, or
   ``unmask_timeout_s``.
2. **Reconstruction.** Each input's self-mask seed comes back from ``threshold`` honest
   shares and is checked against its commitment; an input site that died after
   uploading (up to ``n - threshold`` of them) is unmasked around by the others' shares.
3. **Fold.** Block by block, the masked inputs are summed in Z_2^32, the self masks and
   the dropped sites' pairwise masks are taken off, the sum is decoded from fixed point
   and divided by the inputs' weights: that block of the weighted mean is all the
   strategy sees (``BlockUpdates.mean``; ``stack`` is refused). The spools hold only
   masked words, and no buffer ever holds one site's unmasked values.

A round that cannot be unmasked (fewer than ``threshold`` honest answers, or a dropped
site's pairwise mask that no live site revealed) folds nothing: the master stays, and
the row says why.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common import secagg as sa
from dvla.common.atomic import write_json_atomic
from dvla.common.masked_codec import MASKED
from dvla.common.secagg_round import Roster, check_dealt, pair_label, self_label
from dvla.server.aggregate import BLOCK_ELEMS, AggregationStats, NonFiniteFold, SpoolReader, _finite
from dvla.server.strategy import Strategy
from dvla.v1 import federation_pb2 as pb

log = structlog.get_logger("dvla.server")

LIE = "secagg_lie"


def check_secagg_key(site_id: str, key: bytes) -> None:
    """A registrant under secure aggregation sends a valid X25519 public key."""
    from dvla.server.sites import FederationError

    try:
        if len(key) != sa.KEY_BYTES:
            raise ValueError(f"{len(key)} bytes")
        sa.SiteKeys.generate().pair_seed(key, b"check")  # refuses a low-order point
    except (ValueError, sa.SecAggError) as err:
        raise FederationError(
            "FAILED_PRECONDITION",
            "secagg_key",
            f"site {site_id!r} is refused: the experiment uses secure aggregation and the "
            f"site's X25519 public key (RegisterRequest.secagg_public_key) is not valid "
            f"({err}); a 32-byte key is; upgrade the site's dvla",
        ) from None


class SecAggLie(ValueError):
    """A site's unmasking reveal does not match the commitments of the round."""


class UnmaskFailed(RuntimeError):
    """The round's sum cannot be unmasked; ``reason`` is stable."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass
class Unmasking:
    """One round's unmasking: who is asked what, and what came back."""

    roster: Roster
    inputs: list[str]  # uploads in the sum, site-id order
    dealt: dict[str, pb.SecAggDealt]
    started: float
    answered: set[str] = field(default_factory=set)
    liars: dict[str, str] = field(default_factory=dict)
    shares: dict[str, dict[str, sa.Share]] = field(default_factory=dict)  # dealer -> by revealer
    seeds: dict[tuple[str, str], bytes] = field(default_factory=dict)  # (input, dropped)

    @property
    def dropped(self) -> list[str]:
        return [s for s in self.roster.site_ids if s not in self.inputs]

    def request_for(self, site: str) -> pb.UnmaskRequest | None:
        if site not in self.inputs or site in self.answered or site in self.liars:
            return None
        me = self.roster.index(site)
        return pb.UnmaskRequest(
            round=self.roster.round,
            inputs=self.inputs,
            dealt=[self.dealt[u].encrypted_shares[me] for u in self.inputs],
            dropped=self.dropped,
        )

    def pending(self) -> list[str]:
        return [s for s in self.inputs if s not in self.answered and s not in self.liars]

    def accept(self, site: str, reply: pb.UnmaskReply) -> None:
        """Keep ``site``'s reveals once each matches its commitment (SecAggLie otherwise,
        keeping nothing of the reply)."""
        r = self.roster
        if reply.round != r.round:
            raise ValueError(f"unmask reply for round {reply.round}; unmasking round {r.round}")
        if site not in self.inputs:
            raise ValueError(f"site {site!r} has no input in round {r.round}'s sum to unmask")
        if site in self.answered:
            return  # a retry of a reply already kept
        me = r.index(site)
        got_shares = {s.dealer: s for s in reply.shares}
        if len(got_shares) != len(reply.shares) or set(got_shares) != set(self.inputs):
            raise SecAggLie(
                f"it revealed shares of {sorted(got_shares)[:8]}; the round asks one share of "
                f"each of {self.inputs}"
            )
        shares = {}
        for dealer, s in got_shares.items():
            try:
                share = sa.Share(int(s.x), bytes(s.y))
            except sa.SecAggError as err:
                raise SecAggLie(f"its share of {dealer!r}: {err}") from None
            if share.x != me + 1 or sa.commit(r.context, dealer, share) != bytes(
                self.dealt[dealer].share_commitments[me]
            ):
                raise SecAggLie(
                    f"its share of {dealer!r}'s self-mask seed is not the one {dealer!r} "
                    "dealt it (the commitment does not match)"
                )
            shares[dealer] = share
        got_seeds = {s.peer: bytes(s.seed) for s in reply.seeds}
        if len(got_seeds) != len(reply.seeds) or set(got_seeds) != set(self.dropped):
            raise SecAggLie(
                f"it revealed pairwise seeds with {sorted(got_seeds)[:8]}; the round asks "
                f"for those with the dropped sites {self.dropped}"
            )
        mine = self.dealt[site].pair_commitments
        for peer, seed in got_seeds.items():
            if len(seed) != sa.SEED_BYTES or sa.commit_secret(
                r.context, pair_label(site, peer), seed
            ) != bytes(mine[r.index(peer)]):
                raise SecAggLie(
                    f"its pairwise seed with {peer!r} is not the one it committed to with "
                    "its upload"
                )
        for dealer, share in shares.items():
            self.shares.setdefault(dealer, {})[site] = share
        for peer, seed in got_seeds.items():
            self.seeds[(site, peer)] = seed
        self.answered.add(site)

    def result(self) -> tuple[list[bytes], list[tuple[bytes, int]]]:
        """The inputs' self-mask seeds and the dropped sites' pairwise corrections."""
        r = self.roster
        if len(self.answered) < r.threshold:
            raise UnmaskFailed(
                "secagg_threshold",
                f"{len(self.answered)} of the {len(self.inputs)} input sites answered the "
                f"unmasking honestly; {r.threshold} (the threshold) are needed",
            )
        seeds = []
        for u in self.inputs:
            held = sorted(self.shares.get(u, {}).values(), key=lambda s: s.x)
            secret = sa.reconstruct(held[: r.threshold], r.threshold)
            if sa.commit_secret(r.context, self_label(u), secret) != bytes(
                self.dealt[u].seed_commitment
            ):
                raise UnmaskFailed(
                    "secagg_dealing",
                    f"the shares {u!r} dealt do not reconstruct the seed it committed to",
                )
            seeds.append(secret)
        corrections = []
        for v in self.inputs:
            for d in self.dropped:
                seed = self.seeds.get((v, d))
                if seed is None:
                    raise UnmaskFailed(
                        "secagg_pair_lost",
                        f"{v!r} uploaded, then left before revealing its pairwise seed with "
                        f"{d!r}, which never uploaded: the sum keeps a mask nobody can take "
                        "off",
                    )
                corrections.append((seed, sa.pair_sign(v, d)))
        return seeds, corrections


class SecAggRounds:
    """The server's secure-aggregation state (under the federation's lock)."""

    def __init__(self, config_hash: str, threshold: int | None, max_abs: float) -> None:
        self.config_hash = config_hash
        self.threshold = threshold
        self.max_abs = max_abs
        self.keys: dict[str, bytes] = {}  # site -> its long-term public key
        self.rosters: dict[int, Roster] = {}
        self.dealt: dict[tuple[int, str], pb.SecAggDealt] = {}
        self.unmasking: Unmasking | None = None

    # ----------------------------------------------------------------- rosters
    def roster(self, round: int, weights: dict[str, float], directory: Path) -> Roster:
        """Round ``round``'s roster over the drawn sites (``weights``: theirs, summing to
        1), saved beside its uploads: a restarted server reopens the round with it."""
        saved = self.load_roster(round, directory)
        if saved is not None and set(saved.site_ids) == set(weights):
            return saved
        missing = sorted(s for s in weights if s not in self.keys)
        if missing:
            raise ValueError(f"drawn sites without a secure-aggregation key: {missing}")
        peers = {s: (self.keys[s], w) for s, w in weights.items()}
        r = Roster.make(self.config_hash, round, peers, self.threshold, self.max_abs)
        directory.mkdir(parents=True, exist_ok=True)
        write_json_atomic(directory / "secagg-roster.json", r.to_json())
        self.rosters[round] = r
        return r

    def load_roster(self, round: int, directory: Path) -> Roster | None:
        if round in self.rosters:
            return self.rosters[round]
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            r = Roster.from_json(
                self.config_hash, json.loads((directory / "secagg-roster.json").read_text())
            )
            self.rosters[round] = r
            return r
        return None

    # ----------------------------------------------------------------- uploads
    def check_open(self, round: int, site: str, dealt: pb.SecAggDealt) -> None:
        r = self.rosters.get(round)
        if r is None:
            raise ValueError(f"round {round} has no secure-aggregation roster")
        if not dealt.ByteSize():
            raise ValueError(
                "the upload deals no shares (UploadOpen.secagg): under secure aggregation "
                "every delta comes masked, with its shares"
            )
        check_dealt(r, site, dealt)

    def keep_dealt(self, round: int, site: str, dealt: pb.SecAggDealt, directory: Path) -> None:
        """What ``site`` dealt with its committed upload, kept (on disk too)."""
        path = directory / f"{site}.secagg.pb"
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(dealt.SerializeToString())
        tmp.replace(path)
        self.dealt[(round, site)] = dealt

    def dealt_of(self, round: int, site: str, directory: Path) -> pb.SecAggDealt | None:
        got = self.dealt.get((round, site))
        if got is None:
            with contextlib.suppress(OSError, ValueError):
                got = pb.SecAggDealt.FromString((directory / f"{site}.secagg.pb").read_bytes())
                self.dealt[(round, site)] = got
        return got

    # ----------------------------------------------------------------- unmasking
    def begin(self, round: int, inputs: list[str], directory: Path, now: float) -> Unmasking:
        r = self.rosters[round]
        dealt = {}
        for s in inputs:
            d = self.dealt_of(round, s, directory)
            if d is None:
                raise UnmaskFailed("secagg_dealing", f"no shares are on record for {s!r}")
            dealt[s] = d
        self.unmasking = Unmasking(r, sorted(inputs), dealt, now)
        return self.unmasking

    def end(self, round: int) -> None:
        self.unmasking = None
        self.dealt = {k: v for k, v in self.dealt.items() if k[0] != round}
        self.rosters = {k: v for k, v in self.rosters.items() if k > round}


class _MeanBlock:
    """BlockUpdates over the unmasked sum: its weighted mean only."""

    def __init__(self, weights: np.ndarray, numel: int) -> None:
        self.weights = weights
        self.start = self.stop = 0
        self.scope_numel = numel
        self._mean = np.empty(0, np.float32)

    def mean(self) -> np.ndarray:
        return self._mean.copy()

    def stack(self) -> np.ndarray:
        raise TypeError(
            "secure aggregation gives the strategy the round's weighted mean only; a "
            "strategy that reads every site's update is refused with it"
        )


def fold_masked(
    master: np.ndarray,
    paths: Sequence[Path],
    weights: Sequence[float],
    fp: sa.FixedPoint,
    self_seeds: Sequence[bytes],
    corrections: Sequence[tuple[bytes, int]],
    strategy: Strategy,
    state: dict[str, np.ndarray],
    round: int,
) -> AggregationStats:
    """Fold the unmasked weighted mean of the masked spools ``paths`` into ``master``
    (raises NonFiniteFold as ``aggregate`` does; the caller restores)."""
    t0 = time.perf_counter()
    numel = master.size
    total = float(sum(weights))
    n_block = min(BLOCK_ELEMS, numel)
    acc = np.empty(n_block, np.uint32)
    readers = [SpoolReader(p, numel, MASKED) for p in paths]
    block = _MeanBlock(np.array(weights, np.float32) / np.float32(total), numel)
    with contextlib.ExitStack() as done, np.errstate(over="ignore", invalid="ignore"):
        for r in readers:
            done.callback(r.close)
        strategy.begin_round(round)
        for start in range(0, numel, BLOCK_ELEMS):
            stop = min(start + BLOCK_ELEMS, numel)
            a = acc[: stop - start]
            a.fill(0)
            for r in readers:
                sa.add_into(a, r._bytes(4 * start, 4 * stop, np.uint32))
            sa.unmask_block(a, start, self_seeds, corrections, a)
            mean = fp.decode(a)
            mean /= np.float32(total)
            block.start, block.stop, block._mean = start, stop, mean
            m, st = master[start:stop], {k: v[start:stop] for k, v in state.items()}
            strategy.apply(m, block, st)
            if not _finite(m, st):
                raise NonFiniteFold(round, start)
    return AggregationStats(time.perf_counter() - t0, len(paths), numel)


def summary(u: Unmasking | None, failure: UnmaskFailed | None, seconds: float) -> dict[str, Any]:
    """The round's ``secure_aggregation`` entry of rounds.jsonl."""
    if u is None:
        return {"unmasked": False, "reason": failure.reason if failure else "no_uploads"}
    out: dict[str, Any] = {
        "unmasked": failure is None,
        "inputs": u.inputs,
        "dropped": u.dropped,
        "answered": sorted(u.answered),
        "unresponsive": sorted(set(u.inputs) - u.answered - set(u.liars)),
        "threshold": u.roster.threshold,
        "step": u.roster.fp.step,
        "unmask_s": round(seconds, 6),
    }
    if u.liars:
        out["liars"] = dict(sorted(u.liars.items()))
    if failure is not None:
        out["reason"] = failure.reason
        out["detail"] = str(failure)
    return out
