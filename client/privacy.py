"""The site's privacy stage: its float32 delta clipped and noised before the bf16 cast.

Local DP (``privacy.mode: local``, docs/privacy.md): the site does not trust the server,
so what it uploads is already private: its delta scaled by min(1, C / ||delta||) and
N(0, (sigma C)^2) added to every element. The same stage serves secure aggregation's
masked path (the sites clip because the server never sees an update): with central
noise the sites only clip; with distributed noise each adds its 1/K share of the
variance, sigma C / sqrt(K), K the round's sites, so the unmasked mean of K uniformly
weighted updates carries the central mechanism's N(0, (sigma C / K)^2).

The delta is never whole in memory: ``prepare`` takes its global L2 norm in one pass
over float32 pieces, and ``apply`` privatizes one chunk in place. The noise of elements
[start, start + n) is a function of (seed, start) alone, drawn per aligned block of
NOISE_BLOCK elements: chunks cast by several encoder threads, in any order, or cast
again after a restart, get the same values.

A local-DP site keeps its own accountant (common/accounting.py) in
STATE_DIR/personal/privacy.json: the rounds it uploaded. Its epsilon goes into the
upload's metrics as ``ldp_epsilon``, which the server's rounds.jsonl row carries.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Protocol

import numpy as np
import structlog

from dvla.common.accounting import site_accountant
from dvla.common.atomic import create_secret_once, write_json_atomic
from dvla.common.config import ExperimentConfig

log = structlog.get_logger("dvla.client")

NOISE_BLOCK = 1 << 14  # elements a noise generator covers (one SeedSequence each)
PIECE_ELEMS = 1 << 20  # elements read at a time for the norm pass
LEDGER_FILE = "privacy.json"
KEY_FILE = "privacy.key"


class SiteStage:
    """Clip to ``clip_norm`` (None: no clipping) and add N(0, noise_std^2), per chunk."""

    def __init__(self, clip_norm: float | None, noise_std: float, seed: int) -> None:
        if clip_norm is not None and not clip_norm > 0:
            raise ValueError(f"a site stage's clip_norm must be > 0 or None, got {clip_norm}")
        if not noise_std >= 0:
            raise ValueError(f"a site stage's noise_std must be >= 0, got {noise_std}")
        self.clip_norm = clip_norm
        self.noise_std = float(noise_std)
        self.seed = int(seed)
        self.norm: float | None = None
        self.factor = np.float32(1)

    @classmethod
    def for_experiment(
        cls, exp: ExperimentConfig, round: int, num_sampled: int, seed: int | None = None
    ) -> SiteStage | None:
        """The stage ``exp`` asks of a site in round ``round`` whose noise is shared
        among ``num_sampled`` sites (secure aggregation passes its threshold, the fewest
        inputs a round unmasks with); None: the site uploads its delta as it is.
        ``seed``: the noise's (default: fresh randomness, which the server cannot know)."""
        p = exp.privacy
        if not p.gaussian or p.clip_norm is None:
            return None
        c, sigma = p.clip_norm, p.noise_multiplier or 0.0
        s = p.secure_aggregation
        if p.local:
            std = sigma * c
        elif s is not None and s.noise == "distributed":
            std = sigma * c / math.sqrt(max(1, num_sampled))
        elif s is not None:
            std = 0.0
        else:
            return None  # central DP without secure aggregation: the server clips and noises
        if seed is None:
            seed = int.from_bytes(os.urandom(16), "big")
        return cls(c, std, seed)

    def prepare(self, read_f32_pieces: Iterable[np.ndarray]) -> float:
        """Take the delta's L2 norm (float64 over float32 pieces) and the clip factor;
        returns the norm."""
        total = 0.0
        for piece in read_f32_pieces:
            d = np.asarray(piece, dtype=np.float64).ravel()
            total += float(np.dot(d, d))
        self.norm = math.sqrt(total)
        if self.clip_norm is not None and self.norm > self.clip_norm:
            self.factor = np.float32(self.clip_norm / self.norm)
        else:
            self.factor = np.float32(1)
        return self.norm

    def apply(self, x: np.ndarray, start: int) -> None:
        """Privatize elements [start, start + len(x)) of the delta, ``x``, in place."""
        if self.clip_norm is not None and self.norm is None:
            raise RuntimeError("SiteStage.apply before prepare: the clip factor needs the norm")
        if self.factor != 1:
            x *= self.factor
        if self.noise_std > 0:
            x += self.noise(start, x.size)

    def noise(self, start: int, n: int) -> np.ndarray:
        """N(0, noise_std^2) of elements [start, start + n), float32."""
        out = np.empty(n, np.float32)
        pos, stop = start, start + n
        while pos < stop:
            block = pos // NOISE_BLOCK
            lo = pos - block * NOISE_BLOCK
            hi = min(stop - block * NOISE_BLOCK, NOISE_BLOCK)
            ss = np.random.SeedSequence(self.seed, spawn_key=(block,))
            z = np.random.Generator(np.random.PCG64(ss)).standard_normal(hi, dtype=np.float32)
            out[pos - start : pos - start + hi - lo] = z[lo:hi]
            pos += hi - lo
        out *= np.float32(self.noise_std)
        return out


def delta_pieces(
    pieces: Callable[[int, int], Iterator[tuple[str, int, int, int]]],
    read_delta: Callable[[str, int, int], np.ndarray],
    numel: int,
) -> Iterator[np.ndarray]:
    """The float32 delta, PIECE_ELEMS at a time, through a ScopeStream's ``pieces`` and
    the backend's ``read_delta`` (prepare's argument)."""
    for s in range(0, numel, PIECE_ELEMS):
        for name, a, b, _ in pieces(s, min(numel, s + PIECE_ELEMS)):
            yield read_delta(name, a, b)


def site_seed(personal: Path, round: int) -> int:
    """Round ``round``'s noise seed from the site's secret key (created once, 0600):
    a site that casts its delta again after a restart adds the same noise, where fresh
    noise would let the two uploads be averaged."""
    path = personal / KEY_FILE
    if not path.exists():
        create_secret_once(path, os.urandom(32))
    key = path.read_bytes()
    return int.from_bytes(key, "big") ^ (round << 256)


def charge_upload(exp: ExperimentConfig, personal: Path, round: int) -> float:
    """Record that the site uploads round ``round`` (once however often it is cast) in
    its ledger; returns the site's epsilon after it (local DP)."""
    path = personal / LEDGER_FILE
    rounds: list[int] = []
    with contextlib.suppress(FileNotFoundError):
        rounds = [int(r) for r in json.loads(path.read_text())["rounds"]]
    if round not in rounds:
        rounds.append(round)
        write_json_atomic(path, {"rounds": sorted(rounds)})
    eps = site_accountant(exp.privacy, len(rounds)).epsilon()
    log.info("privacy.local", round=round, epsilon=eps, rounds=len(rounds))
    return eps


class _Stream(Protocol):
    numel: int
    delta_stage: Callable[[np.ndarray, int], None] | None

    def pieces(self, start: int, stop: int) -> Iterator[tuple[str, int, int, int]]: ...


def install_stage(
    exp: ExperimentConfig,
    stream: _Stream,
    read_delta: Callable[[str, int, int], np.ndarray],
    personal: Path,
    round: int,
) -> dict[str, float]:
    """Set (or clear) ``stream``'s delta stage for round ``round``'s upload under local
    DP, after training; the metrics the upload then carries (``ldp_epsilon``). Secure
    aggregation's masked path builds its own stage (``SiteStage.for_experiment`` with the
    round's sites), so none is set on the stream there; the site's ledger is charged
    all the same."""
    stream.delta_stage = None
    if not exp.privacy.local:
        return {}
    if not exp.privacy.secagg:
        stage = SiteStage.for_experiment(exp, round, 1, site_seed(personal, round))
        assert stage is not None  # local DP always has one
        norm = stage.prepare(delta_pieces(stream.pieces, read_delta, stream.numel))
        stream.delta_stage = stage.apply
        log.debug("privacy.stage", round=round, norm=norm, factor=float(stage.factor))
    return {"ldp_epsilon": charge_upload(exp, personal, round)}
