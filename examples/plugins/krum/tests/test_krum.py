"""Krum and Multi-Krum: the selection against a brute-force reading of the paper, and the
plugin through decent-vla's own fold (real spools, the two-pass SurveyingStrategy path)."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
from dvla_krum import KrumConfig
from dvla_krum.strategy import Krum, krum_scores, select

from dvla.common.config import ConfigError, FedAvgConfig, parse_config
from dvla.common.plugins import registry
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits
from dvla.server.aggregate import BLOCK_ELEMS, SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy
from dvla.server.strategy import SurveyingStrategy

# Three blocks and a short tail: the survey must add up every block, not the last.
N = 3 * BLOCK_ELEMS + 123


def _spools(tmp: Path, deltas: dict[str, np.ndarray]) -> list[SpooledUpdate]:
    out = []
    for site, d in deltas.items():
        p = tmp / f"{site}.bin"
        f32_to_bf16_bits(d).tofile(p)
        out.append(SpooledUpdate(site, p, 1.0))
    return out


def _bf(x: np.ndarray) -> np.ndarray:
    return bf16_bits_to_f32(f32_to_bf16_bits(x))


def _fold(tmp: Path, cfg: KrumConfig, deltas: dict[str, np.ndarray]) -> np.ndarray:
    master = np.zeros(N, np.float32)
    aggregate(master, _spools(tmp, deltas), build_strategy(cfg), {}, 1)
    return master


def test_scores_match_the_definition() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 10))
    d = np.array([[np.sum((a - b) ** 2) for b in x] for a in x])
    f = 1
    want = [sorted(np.delete(d[i], i))[: 6 - f - 2] for i in range(6)]
    assert np.allclose(krum_scores(d, f), [sum(w) for w in want])
    # The selection is the argmin (Krum), or the m best (Multi-Krum).
    assert select(d, f, 1) == [int(np.argmin([sum(w) for w in want]))]
    assert select(d, f, 3) == [int(i) for i in np.argsort([sum(w) for w in want])[:3]]


def test_krum_keeps_an_honest_update_and_multi_krum_their_mean(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    honest = {f"site-{i}": (0.01 + 1e-4 * rng.normal(size=N)).astype(np.float32) for i in range(4)}
    deltas = honest | {"site-x": np.full(N, 1e3, np.float32)}  # a Byzantine site
    krum = _fold(tmp_path, KrumConfig(num_malicious=1), deltas)
    assert any(np.array_equal(krum, _bf(d)) for d in honest.values())
    multi = _fold(tmp_path, KrumConfig(num_malicious=1, num_selected=4), deltas)
    want = np.mean([_bf(d) for d in honest.values()], axis=0)
    assert np.allclose(multi, want, atol=1e-6)
    assert float(np.abs(multi).max()) < 0.02
    # FedAvg on the same spools is dragged to the attacker.
    master = np.zeros(N, np.float32)
    aggregate(master, _spools(tmp_path, deltas), build_strategy(FedAvgConfig()), {}, 1)
    assert float(master.min()) > 100


def test_refolding_a_round_selects_the_same_sites_bit_for_bit(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    deltas = {f"site-{i}": rng.normal(size=N).astype(np.float32) for i in range(5)}
    a = _fold(tmp_path, KrumConfig(num_malicious=1, num_selected=2), deltas)
    b = _fold(tmp_path, KrumConfig(num_malicious=1, num_selected=2), deltas)
    assert a.tobytes() == b.tobytes()


def test_it_is_a_two_pass_strategy_of_the_installed_plugin() -> None:
    plugin = registry().get("strategy", "krum")
    assert plugin.distribution == "dvla-krum"
    assert isinstance(build_strategy(KrumConfig()), SurveyingStrategy)
    assert isinstance(build_strategy(KrumConfig()), Krum)


def test_the_yaml_section_is_validated_with_its_path() -> None:
    exp = {"name": "k", "backend": {"name": "numpy"}}
    cfg = parse_config(exp | {"fl": {"strategy": {"name": "krum", "num_selected": 2}}})
    assert cfg.fl.strategy == KrumConfig(num_selected=2)
    with pytest.raises(ConfigError, match=r"fl.strategy.num_selected: Input should be greater"):
        parse_config(exp | {"fl": {"strategy": {"name": "krum", "num_selected": 0}}})


def test_every_pair_is_counted_once_in_the_gram_distance() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 50))
    g = x @ x.T
    diag = np.diag(g)
    sq = diag[:, None] + diag[None, :] - 2 * g
    for i, j in combinations(range(4), 2):
        assert np.isclose(sq[i, j], np.sum((x[i] - x[j]) ** 2))
