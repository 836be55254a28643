"""The site's spool: each round's delta is written here before it is uploaded.

A site whose process restarts mid-upload finds its delta (and the digest of the global it
was trained from) and resumes the upload instead of training the round again.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvla.common.atomic import write_bytes_atomic, write_json_atomic


@dataclass
class SpooledDelta:
    round: int
    global_sha256: str  # the broadcast the delta was trained from
    sha256: str  # of the bf16 stream
    num_samples: int
    num_episodes: int
    metrics: dict[str, float]
    path: Path

    # The bits when they are still in memory (just trained); else read from the file.
    in_memory: np.ndarray | None = None

    def bits(self) -> np.ndarray:
        if self.in_memory is not None:
            return self.in_memory
        return np.fromfile(self.path, dtype=np.uint16)


class Spool:
    def __init__(self, state_dir: Path, keep: int = 2) -> None:
        self.dir = state_dir / "spool"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.keep = keep

    def _paths(self, round: int) -> tuple[Path, Path]:
        stem = f"round-{round:06d}.delta"
        return self.dir / f"{stem}.bf16", self.dir / f"{stem}.json"

    def put(self, round: int, bits: np.ndarray, *, global_sha256: str, sha256: str,
            num_samples: int, num_episodes: int, metrics: dict[str, float]) -> SpooledDelta:
        data, meta = self._paths(round)
        write_bytes_atomic(data, memoryview(np.ascontiguousarray(bits)).cast("B"))
        info: dict[str, Any] = {"round": round, "global_sha256": global_sha256,
                                "sha256": sha256, "num_samples": num_samples,
                                "num_episodes": num_episodes, "metrics": metrics}
        write_json_atomic(meta, info)
        self._prune()
        return SpooledDelta(path=data, **info)

    def get(self, round: int) -> SpooledDelta | None:
        data, meta = self._paths(round)
        if not (data.exists() and meta.exists()):
            return None
        info = json.loads(meta.read_text())
        return SpooledDelta(path=data, **info)

    def _prune(self) -> None:
        metas = sorted(self.dir.glob("round-*.delta.json"))
        for m in metas[:-self.keep] if self.keep else []:
            m.unlink(missing_ok=True)
            m.with_name(m.name.replace(".json", ".bf16")).unlink(missing_ok=True)
