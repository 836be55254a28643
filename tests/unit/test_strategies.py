"""One contract suite for every strategy, and each one's maths against numpy references."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dvla.common.config import (
    FedAdagradConfig,
    FedAdamConfig,
    FedAvgConfig,
    FedAvgMConfig,
    FedProxConfig,
    FedYogiConfig,
    MedianConfig,
    TrimmedMeanConfig,
)
from dvla.common.round_config import check_round_config
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server import aggregate as agg_mod
from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy
from dvla.server.strategy import Strategy

CONFIGS = [
    FedAvgConfig(),
    FedAvgConfig(server_lr=0.5),
    FedProxConfig(mu=0.01),
    FedAvgMConfig(momentum=0.9),
    FedAdamConfig(lr=0.01),
    FedYogiConfig(lr=0.01),
    FedAdagradConfig(lr=0.01),
    MedianConfig(),
    TrimmedMeanConfig(beta=0.2),
]
IDS = [
    "fedavg",
    "fedavg-lr",
    "fedprox",
    "fedavgm",
    "fedadam",
    "fedyogi",
    "fedadagrad",
    "median",
    "trimmed_mean",
]
N = 5000


def _spool(
    tmp: Path, deltas: dict[str, np.ndarray], weights: dict[str, float], tag: str = ""
) -> list[SpooledUpdate]:
    out = []
    for site, d in deltas.items():
        p = tmp / f"{tag}{site}.bin"
        f32_to_bf16_bits(d).tofile(p)
        out.append(SpooledUpdate(site, p, weights[site]))
    return out


def _bf(x: np.ndarray) -> np.ndarray:
    from dvla.common.tensors import bf16_bits_to_f32

    return bf16_bits_to_f32(f32_to_bf16_bits(x)).astype(np.float64)


def _state(s: Strategy, n: int) -> dict[str, np.ndarray]:
    return {k: np.zeros(n, np.float32) for k in s.state_names}


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_zero_delta_leaves_master_unchanged(cfg, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    s = build_strategy(cfg)
    master = np.random.default_rng(0).standard_normal(N).astype(np.float32)
    before = master.copy()
    ups = _spool(
        tmp_path, {"a": np.zeros(N, np.float32), "b": np.zeros(N, np.float32)}, {"a": 1, "b": 3}
    )
    state = _state(s, N)
    aggregate(master, ups, s, state, 1)
    assert np.array_equal(master, before)
    assert set(state) == set(s.state_names)
    assert all(v.shape == (N,) and v.dtype == np.float32 for v in state.values())


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_arrival_order_does_not_change_the_master(cfg, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(1)
    deltas = {f"site-{i}": rng.standard_normal(N).astype(np.float32) * 1e-2 for i in range(5)}
    weights = {k: float(i + 1) for i, k in enumerate(deltas)}
    results = []
    for perm in ([0, 1, 2, 3, 4], [4, 2, 0, 3, 1]):
        s = build_strategy(cfg)
        master = np.ones(N, np.float32)
        keys = [list(deltas)[i] for i in perm]
        ups = _spool(tmp_path, {k: deltas[k] for k in keys}, weights, tag=str(perm[0]))
        state = _state(s, N)
        for r in (1, 2):
            aggregate(master, ups, s, state, r)
        results.append(master.tobytes())
    assert results[0] == results[1]


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_state_round_trips_through_a_fresh_instance(cfg, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(2)
    rounds = [
        {
            "a": rng.standard_normal(N).astype(np.float32) * 1e-2,
            "b": rng.standard_normal(N).astype(np.float32) * 1e-2,
        }
        for _ in range(4)
    ]
    w = {"a": 2.0, "b": 1.0}
    s = build_strategy(cfg)
    m1 = np.zeros(N, np.float32)
    st1 = _state(s, N)
    for r, d in enumerate(rounds, 1):
        aggregate(m1, _spool(tmp_path, d, w, f"x{r}"), s, st1, r)
    s2 = build_strategy(cfg)
    m2 = np.zeros(N, np.float32)
    st2 = _state(s2, N)
    for r, d in enumerate(rounds[:2], 1):
        aggregate(m2, _spool(tmp_path, d, w, f"y{r}"), s2, st2, r)
    s3 = build_strategy(cfg)  # "restart": a new instance restored from the saved state
    s3.load_scalar_state(s2.scalar_state())
    st3 = {k: v.copy() for k, v in st2.items()}
    m3 = m2.copy()
    for r, d in enumerate(rounds[2:], 3):
        aggregate(m3, _spool(tmp_path, d, w, f"z{r}"), s3, st3, r)
    assert m3.tobytes() == m1.tobytes()


def _reference(name: str, cfg, rounds, w):  # type: ignore[no-untyped-def]
    """Float64 numpy references, written from the papers' update rules."""
    x = np.zeros(N)
    m = np.zeros(N)
    v = np.zeros(N)
    total = sum(w.values())
    for d in rounds:
        mean = sum(w[k] / total * _bf(d[k]) for k in d)
        if name == "median":
            x = x + np.median(np.stack([_bf(d[k]) for k in sorted(d)]), axis=0)
        elif name == "trimmed_mean":
            s = np.sort(np.stack([_bf(d[k]) for k in sorted(d)]), axis=0)
            k = int(cfg.beta * len(d))
            x = x + s[k : len(d) - k].mean(axis=0)
        elif name in ("fedavg", "fedprox"):
            x = x + getattr(cfg, "server_lr", 1.0) * mean
        elif name == "fedavgm":
            m = cfg.momentum * m + mean
            x = x + cfg.server_lr * m
        else:
            m = cfg.beta1 * m + (1 - cfg.beta1) * mean
            if name == "fedadam":
                v = cfg.beta2 * v + (1 - cfg.beta2) * mean**2
            elif name == "fedyogi":
                v = v - (1 - cfg.beta2) * mean**2 * np.sign(v - mean**2)
            else:
                v = v + mean**2
            x = x + cfg.lr * m / (np.sqrt(v) + cfg.tau)
    return x


@pytest.mark.parametrize("cfg", CONFIGS, ids=IDS)
def test_maths_match_numpy_reference_over_rounds(cfg, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    rounds = [
        {s: rng.standard_normal(N).astype(np.float32) * 1e-2 for s in "abcde"} for _ in range(5)
    ]
    w = {"a": 100.0, "b": 250.0, "c": 50.0, "d": 10.0, "e": 75.0}
    s = build_strategy(cfg)
    master = np.zeros(N, np.float32)
    st = _state(s, N)
    for r, d in enumerate(rounds, 1):
        aggregate(master, _spool(tmp_path, d, w, f"r{r}"), s, st, r)
    want = _reference(cfg.name, cfg, rounds, w)
    np.testing.assert_allclose(master, want, rtol=1e-4, atol=1e-6)


def test_block_boundaries_do_not_matter(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(4)
    d = {
        "a": rng.standard_normal(N).astype(np.float32),
        "b": rng.standard_normal(N).astype(np.float32),
    }
    w = {"a": 1.0, "b": 2.0}
    out = []
    # 777-element blocks straddle the 8 KiB windows the spools are mapped in.
    for block, window in ((N, agg_mod.WINDOW_BYTES), (777, 8192)):
        monkeypatch.setattr(agg_mod, "BLOCK_ELEMS", block)
        monkeypatch.setattr(agg_mod, "WINDOW_BYTES", window)
        s = build_strategy(FedAdamConfig())
        m = np.zeros(N, np.float32)
        aggregate(m, _spool(tmp_path, d, w, str(block)), s, _state(s, N), 1)
        out.append(m.tobytes())
    assert out[0] == out[1]


def test_norm_clipping_bounds_each_update(tmp_path: Path) -> None:
    big = np.full(N, 1.0, np.float32)  # norm sqrt(N)
    s = build_strategy(FedAvgConfig())
    m = np.zeros(N, np.float32)
    aggregate(m, _spool(tmp_path, {"a": big}, {"a": 1.0}), s, {}, 1, clip_norm=1.0)
    assert abs(float(np.linalg.norm(m)) - 1.0) < 1e-3


def test_fedprox_configures_mu_and_others_configure_nothing() -> None:
    assert build_strategy(FedProxConfig(mu=0.01)).configure_round(1) == {"proximal_mu": 0.01}
    assert all(build_strategy(c).configure_round(1) == {} for c in CONFIGS if c.name != "fedprox")


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: c.name)
def test_every_round_configuration_is_one_a_site_knows(cfg) -> None:  # type: ignore[no-untyped-def]
    s = build_strategy(cfg)
    for r in (1, 2, 50):
        config = s.configure_round(r)
        assert check_round_config(config) == config


def test_robust_aggregators_ignore_an_outlier_site(tmp_path: Path) -> None:
    good = {f"s{i}": np.full(N, 0.01, np.float32) for i in range(4)}
    bad = {"evil": np.full(N, 1e4, np.float32)}
    for cfg in (MedianConfig(), TrimmedMeanConfig(beta=0.2)):
        s = build_strategy(cfg)
        m = np.zeros(N, np.float32)
        aggregate(
            m, _spool(tmp_path, good | bad, dict.fromkeys(good | bad, 1.0), cfg.name), s, {}, 1
        )
        assert np.allclose(m, 0.01, rtol=1e-2), cfg.name
