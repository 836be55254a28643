"""Round checkpoints: the float32 master, the strategy state and the round's metadata.

Each checkpoint is a directory ``checkpoints/round-NNNNNN/`` holding ``master.safetensors``
(one tensor per scope entry), ``strategy.safetensors`` (the strategy's float32 buffers)
and ``meta.json``. It is written under a temporary name and renamed into place, so a
crash or a failed write (disk full, I/O error) leaves the previous checkpoint as it was.
The last ``keep`` checkpoints are kept.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvla.common.atomic import fsync_dir, write_json_atomic
from dvla.common.safetensors_flat import read_arrays, read_flat, write_arrays, write_flat
from dvla.common.state_layout import (
    MASTER_FILE,
    META_FILE,
    STRATEGY_FILE,
    round_dir_name,
    round_dirs,
)
from dvla.common.tensors import Manifest, TensorSpec

# Test-only fault injection, read by the store when it is created:
# DVLA_FAULT_CHECKPOINT_WRITE=ROUND[:ATTEMPTS] makes writing the checkpoint of round ROUND
# fail with ENOSPC after its master file is written (the first ATTEMPTS tries; every try
# when ATTEMPTS is left out). It lets a test see how a real server process handles a full
# disk. Never set it outside tests.
FAULT_ENV = "DVLA_FAULT_CHECKPOINT_WRITE"


def _fault_from_env() -> tuple[int, int] | None:
    value = os.environ.get(FAULT_ENV, "").strip()
    if not value:
        return None
    round_s, _, attempts_s = value.partition(":")
    try:
        return int(round_s), int(attempts_s) if attempts_s else 1 << 30
    except ValueError:
        raise ValueError(
            f"{FAULT_ENV}={value!r} is not ROUND or ROUND:ATTEMPTS (test-only fault injection)"
        ) from None


class CheckpointError(RuntimeError):
    """A checkpoint could not be written or read; the previous one is intact."""


@dataclass
class Checkpoint:
    round: int
    manifest: Manifest
    master: np.ndarray  # flat float32
    strategy_state: dict[str, np.ndarray]
    meta: dict[str, Any]


def manifest_to_json(m: Manifest) -> list[dict[str, Any]]:
    return [{"name": s.name, "shape": list(s.shape), "dtype": s.dtype} for s in m.tensors]


def manifest_from_json(items: Any) -> Manifest:
    """The manifest a checkpoint's meta.json records (ValueError when it is not one)."""
    if not isinstance(items, list) or not all(
        isinstance(i, dict)
        and isinstance(i.get("name"), str)
        and isinstance(i.get("dtype"), str)
        and isinstance(i.get("shape"), list)
        and all(type(d) is int for d in i["shape"])
        for i in items
    ):
        raise ValueError("meta.json's manifest is not a list of {name, shape, dtype}")
    return Manifest.of(TensorSpec(i["name"], tuple(i["shape"]), i["dtype"]) for i in items)


class CheckpointStore:
    def __init__(self, root: Path, keep: int = 3) -> None:
        self.root = root
        self.keep = keep
        root.mkdir(parents=True, exist_ok=True)
        self._fault = _fault_from_env()

    def drop_partial(self) -> None:
        """Remove half-written checkpoints of a process killed mid-write. Only the server
        that holds the state directory's lock may call it (no other writer owns them)."""
        for tmp in self.root.glob(".tmp-*"):
            shutil.rmtree(tmp, ignore_errors=True)

    def _dir(self, round: int) -> Path:
        return self.root / round_dir_name(round)

    def rounds(self) -> list[int]:
        """Rounds with a complete checkpoint (its meta.json is written last)."""
        return [r for r, p in round_dirs(self.root) if (p / META_FILE).exists()]

    def latest(self) -> int | None:
        r = self.rounds()
        return r[-1] if r else None

    def save(self, ckpt: Checkpoint) -> Path:
        final = self._dir(ckpt.round)
        tmp = self.root / f".tmp-{final.name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            tmp.mkdir()
            write_flat(
                tmp / MASTER_FILE,
                ckpt.manifest,
                ckpt.master,
                metadata={"round": str(ckpt.round), "format": "dvla-master-v1"},
            )
            self._injected_fault(ckpt.round)
            write_arrays(
                tmp / STRATEGY_FILE,
                [(k, v) for k, v in sorted(ckpt.strategy_state.items())],
            )
            meta = dict(ckpt.meta, round=ckpt.round, manifest=manifest_to_json(ckpt.manifest))
            write_json_atomic(tmp / META_FILE, meta)
            fsync_dir(tmp)
            if final.exists():  # a re-run of the same round after a crash: replace it
                shutil.rmtree(final)
            os.rename(tmp, final)
            fsync_dir(self.root)
        except OSError as err:
            shutil.rmtree(tmp, ignore_errors=True)
            raise CheckpointError(
                f"could not write checkpoint of round {ckpt.round} under "
                f"{self.root}: {err}; the previous checkpoint is intact"
            ) from err
        self._prune()
        return final

    def _injected_fault(self, round: int) -> None:
        if self._fault is None or self._fault[0] != round or self._fault[1] <= 0:
            return
        self._fault = (round, self._fault[1] - 1)
        raise OSError(errno.ENOSPC, f"No space left on device (injected by {FAULT_ENV})")

    def _prune(self) -> None:
        for r in self.rounds()[: -self.keep]:
            shutil.rmtree(self._dir(r), ignore_errors=True)

    def load(self, round: int | None = None) -> Checkpoint | None:
        if round is None:
            round = self.latest()
            if round is None:
                return None
        d = self._dir(round)
        try:
            meta = json.loads((d / META_FILE).read_text())
            if (
                not isinstance(meta, dict)
                or not isinstance(meta.get("initial_sha256"), str)
                or type(meta.get("completed_rounds")) is not int
            ):
                raise ValueError("meta.json is not a checkpoint's metadata")
            manifest = manifest_from_json(meta["manifest"])
            master = read_flat(d / MASTER_FILE, manifest)
            state = read_arrays(d / STRATEGY_FILE)
        except (OSError, ValueError, KeyError) as err:
            raise CheckpointError(f"checkpoint {d} is unreadable: {err}") from err
        return Checkpoint(round, manifest, master, state, meta)
