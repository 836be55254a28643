"""Server-side strategy cost per round, against the aggregation itself, on one scope.

    python bench/strategies.py [--params 50e6] [--sites 2 8 16]

"aggregation" is the weighted mean of the sites' spooled bf16 deltas (what every
strategy needs); each strategy's own cost is its round time minus that. Prints figures,
asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from dvla.common import config as C
from dvla.common.memory import tune_malloc
from dvla.common.round_config import ConfigValue
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy
from dvla.server.strategy import BlockUpdates


class MeanOnly:
    """The aggregation alone: compute the weighted mean, apply nothing."""

    name = "mean-only"
    state_names: tuple[str, ...] = ()

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}

    def begin_round(self, round: int) -> None:
        return None

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        updates.mean()

    def scalar_state(self) -> dict[str, Any]:
        return {}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        return None


def timed(strategy: Any, master: np.ndarray, ups: list[SpooledUpdate], reps: int) -> float:
    state = {k: np.zeros_like(master) for k in strategy.state_names}
    aggregate(master, ups, strategy, state, 1)  # warm the page cache and the buffers
    best = float("inf")
    for r in range(reps):
        t0 = time.perf_counter()
        aggregate(master, ups, strategy, state, r + 2)
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--params", type=float, default=50e6)
    ap.add_argument(
        "--sites", type=int, nargs="+", default=[2, 8, 16], help="site counts (8 is the paper's K)"
    )
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    tune_malloc()
    for sites in a.sites:
        run(int(a.params), sites, a.reps)
    return 0


def run(n: int, sites: int, reps: int) -> None:
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as d:
        ups = []
        for i in range(sites):
            p = Path(d) / f"s{i}.bin"
            f32_to_bf16_bits(rng.standard_normal(n, dtype=np.float32) * 1e-3).tofile(p)
            ups.append(SpooledUpdate(f"site-{i}", p, 100.0 + i))
        master = np.zeros(n, np.float32)
        base = timed(MeanOnly(), master, ups, reps)
        print(
            f"\nscope {n / 1e6:.0f}M params, {sites} sites; aggregation (weighted mean) "
            f"{base:.3f} s = {base / n * 1e9:.2f} ns/param = "
            f"{sites * n / base / 1e9:.2f} Gparam/s folded"
        )
        print(
            f"{'strategy':<14} {'round s':>8} {'strategy s':>10} {'ns/param':>9} "
            f"{'vs aggregation':>14}"
        )
        for cfg in (
            C.FedAvgConfig(),
            C.FedAvgMConfig(),
            C.FedProxConfig(),
            C.FedAdamConfig(),
            C.FedYogiConfig(),
            C.FedAdagradConfig(),
            C.MedianConfig(),
            C.TrimmedMeanConfig(),
        ):
            t = timed(build_strategy(cfg), master, ups, reps)
            own = max(t - base, 0.0)
            print(
                f"{cfg.name:<14} {t:>8.3f} {own:>10.3f} {own / n * 1e9:>9.2f} {own / base:>13.2f}x"
            )


if __name__ == "__main__":
    sys.exit(main())
