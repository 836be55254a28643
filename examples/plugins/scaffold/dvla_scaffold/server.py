"""The server half of SCAFFOLD: x and c, the two halves of the scope, each its own fold.

The flat scope is [x ; c] (``control_scope``), so element ``i`` is the model's for
``i < scope_numel / 2`` and a control variate's after. Per block (Karimireddy et al.,
Alg. 1, lines 16-17, with the sites' sample weights):

    x <- x + eta_g * mean_S(dy_i)        c <- c + |S| / N * mean_S(dc_i)
"""

from __future__ import annotations

import numpy as np

from dvla.server.strategy import BlockUpdates, StrategyContext, StrategyDefaults
from dvla_scaffold import ScaffoldConfig


class Scaffold(StrategyDefaults):
    name = "scaffold"

    def __init__(self, server_lr: float, num_sites: int) -> None:
        self.server_lr = np.float32(server_lr)
        self.num_sites = num_sites

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        if updates.scope_numel % 2:
            raise ValueError(f"a SCAFFOLD scope has an even length, not {updates.scope_numel}")
        half = updates.scope_numel // 2
        mean = updates.mean()
        split = min(max(half - updates.start, 0), mean.size)  # first element of c here
        model, control = mean[:split], mean[split:]
        if self.server_lr != 1:
            model *= self.server_lr
        control *= np.float32(len(updates.weights) / self.num_sites)
        master += mean


def build(cfg: ScaffoldConfig, ctx: StrategyContext) -> Scaffold:
    return Scaffold(cfg.server_lr, ctx.num_sites)
