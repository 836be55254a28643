"""The server half of Krum: a two-pass strategy over decent-vla's block-wise fold.

Krum scores each update by the squared distances to its closest others over the whole
scope, so it cannot choose block by block. It is a ``SurveyingStrategy``
(server/strategy.py): ``survey`` accumulates the sites x sites Gram matrix of the updates
block by block (float64, in the fold's fixed block and site order, so a round refolded
after a restart chooses the same sites), the first ``apply`` turns it into the selection,
and every ``apply`` adds the selected updates' weighted mean. Memory is the k x k matrix
and the fold's block buffers.
"""

from __future__ import annotations

import numpy as np
import structlog

from dvla.server.strategy import BlockUpdates, StrategyContext, StrategyDefaults
from dvla_krum import KrumConfig

log = structlog.get_logger("dvla.krum")


def krum_scores(sq_dist: np.ndarray, num_malicious: int) -> np.ndarray:
    """Each update's Krum score: the sum of its squared distances to its n - f - 2
    nearest others (at least 1, as Flower's ``aggregate_krum`` does)."""
    n = sq_dist.shape[0]
    closest = max(1, n - num_malicious - 2)
    scores = np.empty(n)
    for i in range(n):
        others = np.delete(sq_dist[i], i)
        scores[i] = np.sort(others)[: min(closest, n - 1)].sum() if n > 1 else 0.0
    return scores


def select(sq_dist: np.ndarray, num_malicious: int, num_selected: int) -> list[int]:
    """The indices of the ``num_selected`` best-scored updates, best first (a tie goes
    to the lower index: the site-id order of the fold)."""
    scores = krum_scores(sq_dist, num_malicious)
    order = np.argsort(scores, kind="stable")
    return [int(i) for i in order[: min(num_selected, len(order))]]


class Krum(StrategyDefaults):
    name = "krum"

    def __init__(self, num_malicious: int, num_selected: int, server_lr: float) -> None:
        self.num_malicious = num_malicious
        self.num_selected = num_selected
        self.server_lr = np.float32(server_lr)
        self._gram: np.ndarray | None = None
        self._weights: np.ndarray | None = None  # per update: 0 unless selected
        self._round = 0

    def begin_round(self, round: int) -> None:
        self._gram, self._weights, self._round = None, None, round

    def survey(self, updates: BlockUpdates) -> None:
        s = updates.stack().astype(np.float64)
        g = s @ s.T
        self._gram = g if self._gram is None else self._gram + g

    def _selection(self, updates: BlockUpdates) -> np.ndarray:
        if self._weights is None:
            if self._gram is None:
                raise RuntimeError("krum: apply before survey (not a SurveyingStrategy fold?)")
            diag = np.diag(self._gram)
            sq = np.maximum(diag[:, None] + diag[None, :] - 2 * self._gram, 0.0)
            chosen = select(sq, self.num_malicious, self.num_selected)
            w = np.zeros(len(diag), dtype=np.float64)
            w[chosen] = np.asarray(updates.weights, dtype=np.float64)[chosen]
            self._weights = (w / w.sum()).astype(np.float32)
            log.info("krum.selected", round=self._round, updates=chosen, of=len(diag))
        return self._weights

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        w = self._selection(updates)
        stack = updates.stack()
        mean = np.zeros(stack.shape[1], dtype=np.float32)
        for i in np.flatnonzero(w):
            mean += w[i] * stack[i]
        if self.server_lr != 1:
            mean *= self.server_lr
        master += mean


def build(cfg: KrumConfig, ctx: StrategyContext) -> Krum:
    return Krum(cfg.num_malicious, cfg.num_selected, cfg.server_lr)
