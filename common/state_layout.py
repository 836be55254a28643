"""The aggregation server's state directory (``dvla-server --state-dir``), named once.

::

    STATE/
      .server.lock              one server per directory (flock)
      metrics.prom              the server's final counters, written when it exits
      rounds.jsonl, rounds.csv  one row per completed round
      checkpoints/
        round-NNNNNN/           master.safetensors, strategy.safetensors, meta.json
        .tmp-round-NNNNNN-PID/  a checkpoint being written (renamed into place)
      uploads/
        round-NNNNNN/           the round's upload records and open sessions (uploads.py),
                                and selected.json, the sites it was opened with
        slots/                  spool slots SITE.KIND.PARITY.bin, rewritten in place
      broadcast/
        frames-PARITY.bin       the round's encoded broadcast, by the round's parity

The server writes it; ``decent-vla`` (the run report, progress, evaluation, export)
reads it under ``RUN/server``. It lives in ``common`` for that reason: the server and the
client's tools never import each other. Changing a name here changes the on-disk
format: existing state directories would no longer resume.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

_ROUND_PREFIX = "round-"
MASTER_FILE = "master.safetensors"
STRATEGY_FILE = "strategy.safetensors"
META_FILE = "meta.json"


def round_dir_name(round: int) -> str:
    return f"{_ROUND_PREFIX}{round:06d}"


def round_dirs(parent: Path) -> list[tuple[int, Path]]:
    """The ``round-NNNNNN`` directories under ``parent``, by round (none if it is absent)."""
    if not parent.is_dir():
        return []
    out = []
    for p in parent.iterdir():
        if not p.name.startswith(_ROUND_PREFIX) or not p.is_dir():
            continue
        try:
            out.append((int(p.name.removeprefix(_ROUND_PREFIX)), p))
        except ValueError:
            continue
    return sorted(out)


def slot_path(uploads: Path, site_id: str, kind: str, round: int) -> Path:
    """A site's spool slot for ``kind`` uploads of rounds of ``round``'s parity, in the
    uploads directory ``uploads`` (beside its round directories)."""
    return uploads / "slots" / f"{site_id}.{kind}.{round % 2}.bin"


@dataclass(frozen=True)
class StateLayout:
    root: Path

    @property
    def lock(self) -> Path:
        return self.root / ".server.lock"

    @property
    def stats(self) -> Path:
        """The sites' feature statistics (sites/<id>.stats, as each sent them at
        registration) and the pooled normalizer (pooled.json): server/feature_stats.py."""
        return self.root / "stats"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.prom"

    @property
    def privacy(self) -> Path:
        """Central DP's noise key (privacy/noise.key: server/privacy.py)."""
        return self.root / "privacy"

    @property
    def stopped_early(self) -> Path:
        """Why the run ended before fl.rounds (the privacy budget), once it has."""
        return self.root / "stopped_early.json"

    @property
    def rounds_jsonl(self) -> Path:
        return self.root / "rounds.jsonl"

    @property
    def rounds_csv(self) -> Path:
        return self.root / "rounds.csv"

    # ----------------------------------------------------------------- checkpoints
    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    def checkpoint(self, round: int) -> Path:
        return self.checkpoints / round_dir_name(round)

    def checkpoint_master(self, round: int) -> Path:
        return self.checkpoint(round) / MASTER_FILE

    def checkpoint_dirs(self) -> list[tuple[int, Path]]:
        """Every checkpoint directory by round, whatever it holds (complete ones have
        META_FILE: it is written last)."""
        return round_dirs(self.checkpoints)

    # ----------------------------------------------------------------- uploads
    @property
    def uploads(self) -> Path:
        return self.root / "uploads"

    def round_uploads(self, round: int) -> Path:
        return self.uploads / round_dir_name(round)

    def selection(self, round: int) -> Path:
        return self.round_uploads(round) / "selected.json"

    def slot(self, site_id: str, kind: str, round: int) -> Path:
        return slot_path(self.uploads, site_id, kind, round)

    def kind_slots(self, kind: str) -> list[Path]:
        """Every site's spool slots of ``kind`` uploads."""
        return sorted(self.slot("*", kind, 0).parent.glob(f"*.{kind}.*.bin"))

    # ----------------------------------------------------------------- broadcast
    @property
    def broadcast(self) -> Path:
        return self.root / "broadcast"

    def broadcast_frames(self, round: int) -> Path:
        """Two files, by the round's parity, rewritten in place: their page cache is
        reused, and a download still reading the last round's frames is not
        overwritten by the next one."""
        return self.broadcast / f"frames-{round % 2}.bin"
