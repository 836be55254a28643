"""Huge finite updates (issue 25, item 1): norms without overflow, clipping that scales
instead of dropping, the norm bounds, and a fold refused when it would make the master
non-finite, then folded again without the sites responsible."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from dvla.common import tensors
from dvla.common.config import FedAdamConfig, FedAvgConfig, FLConfig
from dvla.common.round_config import ConfigValue
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.aggregate import (
    NonFiniteFold,
    SpooledUpdate,
    aggregate,
    fold_is_finite,
    update_norms,
)
from dvla.server.fold_guard import guarded_fold, norm_violations
from dvla.server.metrics import ServerMetrics
from dvla.server.strategies import build_strategy
from dvla.server.strategy import BlockUpdates, StrategyDefaults

N = 2 * tensors.FAST_MIN + 77  # the kernels' path, and a last block of its own
BF16_MAX = float(np.uint32(0x7F7F0000).view(np.float32))  # 3.3895e38, the largest finite


def _spool(tmp: Path, deltas: dict[str, float | np.ndarray], weight: float = 1.0) -> list:
    out = []
    for site, v in sorted(deltas.items()):
        d = np.full(N, v, np.float32) if isinstance(v, float) else v
        p = tmp / f"{site}.bin"
        f32_to_bf16_bits(d).tofile(p)
        out.append(SpooledUpdate(site, p, weight))
    return out


def _fl(**kw: Any) -> FLConfig:
    return FLConfig(**kw)


@pytest.mark.parametrize("value", [1e20, BF16_MAX])
def test_norms_of_huge_elements_are_finite_and_exact(tmp_path: Path, value: float) -> None:
    (u,) = _spool(tmp_path, {"a": value})
    (n,) = update_norms([u], N)
    bf16 = (f32_to_bf16_bits(np.array([value], np.float32)).astype(np.uint32) << 16).view(
        np.float32
    )
    exact = float(bf16[0]) * math.sqrt(N)
    assert math.isfinite(n) and n == pytest.approx(exact, rel=1e-3)


@pytest.mark.parametrize("value", [1e20, BF16_MAX, -BF16_MAX])
@pytest.mark.parametrize("numpy_form", [False, True])
def test_clipping_scales_a_huge_update_to_the_clip_norm_instead_of_dropping_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, value: float, numpy_form: bool
) -> None:
    if numpy_form:
        monkeypatch.setattr(tensors, "FAST_MIN", 1 << 62)
    m = np.zeros(N, np.float32)
    aggregate(m, _spool(tmp_path, {"a": value}), build_strategy(FedAvgConfig()), {}, 1, 1.0)
    assert np.isfinite(m).all() and (np.sign(m) == np.sign(value)).all()
    assert float(np.linalg.norm(m.astype(np.float64))) == pytest.approx(1.0, rel=1e-2)
    assert m.min() == m.max()  # every element scaled alike


def test_bounds_refuse_the_outlier_and_leave_honest_spread_alone() -> None:
    honest = {"a": 1.0, "b": 3.0, "c": 20.0}  # non-IID sites: 20x apart
    assert norm_violations(honest, None, 100.0) == {}
    got = norm_violations({**honest, "evil": 3.4e41}, None, 100.0)
    assert list(got) == ["evil"] and "fl.max_update_norm_ratio 100" in got["evil"]
    # Two sites: the larger is measured against the smaller one only.
    assert list(norm_violations({"a": 0.01, "evil": 1e6}, None, 100.0)) == ["evil"]
    # No other update, or others of norm 0: nothing to compare with.
    assert norm_violations({"evil": 1e30}, None, 100.0) == {}
    assert norm_violations({"zero": 0.0, "b": 5.0}, None, 100.0) == {}
    over = norm_violations({"a": 1.0, "b": 12.0}, 10.0, None)
    assert list(over) == ["b"] and "exceeds fl.max_update_norm 10" in over["b"]
    assert norm_violations({"a": math.inf, "b": 1.0}, 10.0, None).keys() == {"a"}


def test_the_default_ratio_is_documented_and_leaves_the_config_hash_alone() -> None:
    assert FLConfig().max_update_norm_ratio == 100.0
    assert "max_update_norm" not in json.dumps(FLConfig().model_dump(mode="json"))
    with pytest.raises(ValueError, match="greater than 1"):
        FLConfig(max_update_norm_ratio=1.0)


class _Restorer:
    """The coordinator's restore: the master and state as a checkpoint held them."""

    def __init__(self, master: np.ndarray, state: dict[str, np.ndarray]) -> None:
        self.master, self.state = master, state
        self.saved = master.copy(), {k: v.copy() for k, v in state.items()}
        self.calls = 0

    def __call__(self) -> None:
        self.calls += 1
        np.copyto(self.master, self.saved[0])
        for k, v in self.state.items():
            np.copyto(v, self.saved[1][k])


def _metrics() -> ServerMetrics:
    return ServerMetrics(CollectorRegistry())


def _count(metrics: ServerMetrics, name: str, **labels: str) -> float:
    v = metrics.registry.get_sample_value(name, labels)
    return 0.0 if v is None else v


def test_a_fold_that_would_overflow_is_refused_and_folded_without_the_site(
    tmp_path: Path,
) -> None:
    """The issue's round 3: the master at 3.4e38, one site at the bf16 maximum."""
    start = np.full(N, 3.0e38, np.float32)
    ups = _spool(tmp_path, {"evil": BF16_MAX, "honest": 0.01})
    strategy = build_strategy(FedAvgConfig())
    with pytest.raises(NonFiniteFold):
        aggregate(start.copy(), ups, strategy, {}, 3)
    m = start.copy()
    restore = _Restorer(m, {})
    metrics = _metrics()
    fold = guarded_fold(m, ups, strategy, {}, 3, _fl(max_update_norm_ratio=None), restore, metrics)
    assert restore.calls == 1 and fold.folded == ["honest"]
    assert [(e.site_id, e.reason) for e in fold.excluded] == [("evil", "nonfinite_fold")]
    ref = start.copy()
    aggregate(ref, ups[1:], strategy, {}, 3)
    assert np.isfinite(m).all() and m.tobytes() == ref.tobytes()
    assert _count(
        metrics, "dvla_server_updates_excluded_total", site="evil", reason="nonfinite_fold"
    )
    assert _count(metrics, "dvla_server_updates_rejected_total", reason="nonfinite_fold") == 1


def test_the_default_bound_leaves_the_huge_update_out_before_any_fold(tmp_path: Path) -> None:
    ups = _spool(tmp_path, {"evil": BF16_MAX, "honest": 0.01})
    m = np.zeros(N, np.float32)
    restore = _Restorer(m, {})
    metrics = _metrics()
    strategy = build_strategy(FedAvgConfig())
    fold = guarded_fold(m, ups, strategy, {}, 1, _fl(), restore, metrics)
    assert restore.calls == 0 and fold.folded == ["honest"]
    assert [(e.site_id, e.reason) for e in fold.excluded] == [("evil", "update_norm")]
    ref = np.zeros(N, np.float32)
    aggregate(ref, ups[1:], strategy, {}, 1)
    assert m.tobytes() == ref.tobytes()
    assert _count(metrics, "dvla_server_updates_rejected_total", reason="update_norm") == 1


class _Sum(StrategyDefaults):
    """Adds every site's delta (no mean): two updates can overflow where each alone does not."""

    name = "sum"

    def apply(self, master: np.ndarray, updates: BlockUpdates, state: dict) -> None:
        master += updates.stack().sum(axis=0)

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}


def test_when_no_site_alone_overflows_the_largest_norm_goes_first(tmp_path: Path) -> None:
    ups = _spool(tmp_path, {"a": 2.0e38, "b": 2.5e38, "c": 0.5})
    m = np.zeros(N, np.float32)
    restore = _Restorer(m, {})
    fold = guarded_fold(m, ups, _Sum(), {}, 1, _fl(max_update_norm_ratio=None), restore, _metrics())
    assert fold.folded == ["a", "c"] and [e.site_id for e in fold.excluded] == ["b"]
    ref = np.zeros(N, np.float32)
    aggregate(ref, [ups[0], ups[2]], _Sum(), {}, 1)
    assert np.isfinite(m).all() and m.tobytes() == ref.tobytes()


def test_every_update_left_out_keeps_the_master(tmp_path: Path) -> None:
    ups = _spool(tmp_path, {"a": BF16_MAX})
    m = np.full(N, 3.0e38, np.float32)
    before = m.tobytes()
    fold = guarded_fold(
        m, ups, build_strategy(FedAvgConfig()), {}, 1, _fl(), _Restorer(m, {}), _metrics()
    )
    assert fold.stats is None and fold.folded == [] and m.tobytes() == before


def test_a_trial_fold_changes_nothing(tmp_path: Path) -> None:
    s = build_strategy(FedAdamConfig())
    state = {k: np.full(N, 0.5, np.float32) for k in s.state_names}
    m = np.ones(N, np.float32)
    before = m.tobytes(), {k: v.tobytes() for k, v in state.items()}, s.scalar_state()
    ups = _spool(tmp_path, {"a": 1e20, "b": 0.01})  # FedAdam's v overflows: 1e40
    assert not fold_is_finite(m, ups, s, state, 1)
    assert fold_is_finite(m, ups[1:], s, state, 1)
    assert (m.tobytes(), {k: v.tobytes() for k, v in state.items()}, s.scalar_state()) == before
