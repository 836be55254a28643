"""The round state of the federation: one object, owned by ``Federation``.

``RoundState`` holds what the rounds are about: the global model (``None`` until the
initial scope arrives), the bootstrap in progress, the open round and how many rounds are
done. It has no lock of its own and knows no sites' sessions: ``Federation`` holds it
beside the site registry and the upload sessions, under its one condition variable, and
every reader and writer goes through Federation's methods (the request handlers' and the
coordinator's alike).

The one thing changed outside that lock is the model's arrays: the coordinator folds a
round into the master and the strategy's buffers without holding the lock (seconds to
minutes for a large scope). That is safe because it happens only while no round accepts
uploads: ``Federation.writable_model`` hands the model out only when the open round is
``closing`` (or no round is open), and a closing round refuses every upload
(``check_upload_open``, ``Federation.commit_upload``) until ``Federation.fold_round``
ends it. The folded round's checkpoint is then written from the master while the next
round runs (reading it only), so ``writable_model`` also refuses until
``Federation.complete_round`` says that checkpoint is on disk: ``folded`` is at most one
round ahead of ``completed``.

This module imports neither ``federation`` nor ``upload_rules``: both import it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from dvla.common.round_config import ConfigValue
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import Manifest
from dvla.server.broadcast import BroadcastImage
from dvla.server.sampling import Draw
from dvla.server.sites import FederationError
from dvla.server.uploads import UploadRecord

log = structlog.get_logger("dvla.server")


@dataclass(frozen=True)
class GlobalModel:
    """The global scope: its manifest, the float32 master and the strategy's buffers
    (arrays the coordinator updates in place)."""

    manifest: Manifest
    master: np.ndarray
    strategy_state: dict[str, np.ndarray]
    initial_sha256: str  # the stream digest of the initial scope the master started from


@dataclass
class Bootstrap:
    manifest: Manifest
    initial_sha256: str
    site_id: str  # the site asked to upload the initial scope


@dataclass
class OpenRound:
    number: int
    draw: Draw  # the sites it trains on, its pool and quorum (server/sampling.py)
    opened_at: float
    deadline: float
    broadcast: BroadcastImage
    # The strategy's configuration of the sites' training (Strategy.configure_round),
    # checked against common/round_config.py: the same for every site of the round.
    config: dict[str, ConfigValue] = field(default_factory=dict)
    uploads: dict[str, UploadRecord] = field(default_factory=dict)
    closing: bool = False
    down_raw: int = 0  # broadcast bytes streamed to sites this round
    down_wire: int = 0
    broadcast_s: float = 0.0  # time to encode the broadcast before the round opened

    @property
    def selected(self) -> frozenset[str]:
        return self.draw.sites


@dataclass(frozen=True)
class Plan:
    """What a selected site is told to do for the open round."""

    round: int
    local_steps: int
    config: dict[str, ConfigValue]  # the round's (OpenRound.config)
    deadline_s: float
    # Empty: the round opens before its broadcast's stream digest is known (the download's
    # trailer carries it); ``global_id`` names the global model.
    global_sha256: bytes
    upload_committed_chunks: int
    global_id: bytes
    # The pooled normalizer (common/normalizer.py bytes); empty: the site keeps its own.
    normalizer: bytes = b""
    # Secure aggregation's roster of the round (common/secagg_round.py Roster); None: off.
    secagg: Any = None


@dataclass(frozen=True)
class Recovered:
    """What a round left on disk before a server restart."""

    carried: dict[str, UploadRecord]  # uploads committed for it, by site
    draw: Draw | None  # what it was opened with (None: it never opened)


@dataclass(frozen=True)
class ClosedRound:
    """A round that accepts nothing more: what the coordinator folds and records."""

    number: int
    updates: list[UploadRecord]  # in site-id order
    shards: dict[str, ShardDeclaration]  # as the sites declared them, for the weights
    down_raw: int
    down_wire: int
    broadcast_s: float
    draw: Draw  # the sites it was opened with, its pool and quorum


@dataclass
class RoundState:
    model: GlobalModel | None = None
    bootstrap: Bootstrap | None = None
    open: OpenRound | None = None
    # Rounds folded into the master, and rounds checkpointed: the checkpoint of round
    # ``folded`` is written while the next round runs, so completed <= folded <= completed + 1.
    folded: int = 0
    completed: int = 0

    def scope(self) -> tuple[Manifest | None, str]:
        """The manifest and initial digest a registrant must match, once some site's
        scope is adopted or being uploaded ((None, "") before)."""
        if self.model is not None:
            return self.model.manifest, self.model.initial_sha256
        if self.bootstrap is not None:
            return self.bootstrap.manifest, self.bootstrap.initial_sha256
        return None, ""

    def accepting(self, round: int) -> bool:
        r = self.open
        return r is not None and r.number == round and not r.closing

    def broadcast_for(self, site_id: str, round: int) -> BroadcastImage:
        """The broadcast ``site_id`` may download for ``round``."""
        r = self.open
        if r is None or r.number != round:
            cur = r.number if r else None
            raise FederationError(
                "ABORTED",
                "round_not_open",
                f"round {round} is not open for download (open round: {cur})",
            )
        if site_id not in r.selected:
            # A site reads only what its round plan offers it.
            raise FederationError(
                "PERMISSION_DENIED",
                "not_selected",
                f"site {site_id!r} is not sampled for round {round}; its plan offers no download",
            )
        return r.broadcast

    def count_download(self, round: int, raw: int, wire: int) -> None:
        r = self.open
        if r is not None and r.number == round:
            r.down_raw += raw
            r.down_wire += wire

    def add_upload(self, record: UploadRecord) -> None:
        """A committed delta counts for its round (commit_upload checked it accepts)."""
        r = self.open
        if r is not None and r.number == record.round:
            r.uploads[record.site_id] = record

    def adopt_initial(self, master: np.ndarray, state: dict[str, np.ndarray], sha: str) -> None:
        """The bootstrap site's initial scope is the global model from now on."""
        assert self.bootstrap is not None and self.model is None
        self.model = GlobalModel(self.bootstrap.manifest, master, state, sha)
        self.bootstrap = None

    def open_round(
        self,
        number: int,
        draw: Draw,
        now: float,
        timeout_s: float,
        broadcast: BroadcastImage,
        config: dict[str, ConfigValue],
        carried: dict[str, UploadRecord],
        broadcast_s: float,
    ) -> None:
        assert self.model is not None and self.open is None, "a round is open already"
        self.open = OpenRound(
            number,
            draw,
            now,
            now + timeout_s,
            broadcast,
            config,
            uploads={k: v for k, v in carried.items() if k in draw.sites},
            broadcast_s=broadcast_s,
        )

    def close(self, shards: dict[str, ShardDeclaration]) -> ClosedRound:
        """From here on the open round accepts no upload (see the module's docstring)."""
        r = self.open
        assert r is not None and not r.closing, "no round is open"
        r.closing = True
        updates = sorted(r.uploads.values(), key=lambda u: u.site_id)
        return ClosedRound(
            r.number, updates, dict(shards), r.down_raw, r.down_wire, r.broadcast_s, r.draw
        )

    def writable_model(self) -> GlobalModel:
        """The model, for the coordinator to change outside the lock: refused while a
        round accepts uploads (the invariant the module's docstring states), and while
        the round last folded into it is not checkpointed yet (its checkpoint is being
        written from the master)."""
        if (
            self.model is None
            or (self.open is not None and not self.open.closing)
            or self.folded > self.completed
        ):
            raise RuntimeError(
                "the master is written only while no round accepts uploads and the last "
                f"folded round is checkpointed (open round: "
                f"{self.open.number if self.open else None}, folded: {self.folded}, "
                f"checkpointed: {self.completed}, global model: {self.model is not None})"
            )
        return self.model

    def fold(self, number: int) -> None:
        """Round ``number`` is folded into the master: it is over, the next may open
        while its checkpoint is written."""
        assert self.open is not None and self.open.closing and self.open.number == number
        assert number == self.completed + 1, "a round folds only onto a checkpointed master"
        self.folded = number
        self.open = None

    def complete(self, number: int) -> None:
        """Round ``number``, the one last folded, is checkpointed (0: the initial global)."""
        assert number == self.folded, f"checkpointed round {number}, folded {self.folded}"
        self.completed = number

    def closable(self, now: float, timeout_s: float, lost: Callable[[str], bool]) -> bool:
        """Whether the open round may close now: every selected site uploaded, or its
        quorum did and the others are lost or the deadline passed. A round short of its
        quorum at its deadline gets another ``timeout_s``."""
        r = self.open
        if r is None or r.closing:
            return False
        got, quorum = len(r.uploads), r.draw.quorum
        if r.selected <= set(r.uploads):
            return True
        if got < quorum:
            if now >= r.deadline:
                r.deadline = now + timeout_s
                log.warning("round.quorum_missed", round=r.number, uploads=got, quorum=quorum)
            return False
        pending = r.selected - set(r.uploads)
        if all(lost(s) for s in pending):
            log.warning("round.sites_lost", round=r.number, sites=sorted(pending))
            return True
        return now >= r.deadline
