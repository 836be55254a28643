"""SCAFFOLD's two halves: the site wrapper over the real numpy backend (the step
correction, option II, the state file), and the server fold over the split scope."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from dvla_scaffold import PREFIX, ScaffoldConfig, control_scope
from dvla_scaffold.site import STATE_FILE, ScaffoldSite

from dvla.client.backend import TrainPlan
from dvla.client.backends import SiteData, build_backend
from dvla.client.backends.numpy_backend import initial_scope, local_update, site_targets
from dvla.common.config import parse_config
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.aggregate import BLOCK_ELEMS, SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy
from dvla.server.strategy import StrategyContext

EXP = {
    "name": "s",
    "backend": {"name": "numpy", "shapes": [[40, 8], [8]], "lr": 0.1},
    "data": {"partitioning": {"num_clients": 4}},
    "fl": {"local_steps": 3, "strategy": {"name": "scaffold"}},
}


def _site(tmp: Path, site: str = "site-0") -> ScaffoldSite:
    exp = parse_config(EXP)
    backend = build_backend(exp, site_id=site, data=SiteData(None), state_dir=tmp)
    assert isinstance(backend, ScaffoldSite)
    return backend


def _round(site: ScaffoldSite, c: dict[str, np.ndarray], tmp: Path) -> None:
    x = site.inner.get_scope()
    site.set_scope(x | {PREFIX + n: a for n, a in c.items()})
    site.scope_received()
    site.train(TrainPlan(1, 3))
    site.save_personal(tmp / "personal")


def test_the_scope_is_the_model_then_one_zero_control_per_tensor(tmp_path: Path) -> None:
    site = _site(tmp_path)
    names = [t.name for t in site.manifest().tensors]
    assert names == ["t000", "t001", f"{PREFIX}t000", f"{PREFIX}t001"]
    assert site.manifest() == control_scope(site.inner.manifest())
    assert all(not a.any() for n, a in site.get_scope().items() if n.startswith(PREFIX))


def test_a_round_is_option_ii_of_the_paper(tmp_path: Path) -> None:
    site = _site(tmp_path)
    cfg = parse_config(EXP).backend
    rng = np.random.default_rng(0)
    c = {n: rng.normal(size=a.shape).astype(np.float32) for n, a in initial_scope(cfg).items()}
    x = initial_scope(cfg)
    _round(site, c, tmp_path)
    # y_i: K steps, each corrected by -lr (c - c_i) with c_i = 0 in round 1.
    y = local_update(x, site_targets(cfg, "site-0"), cfg.lr, 3, correction=c)
    for n in x:
        np.testing.assert_array_equal(site.read_delta(n, 0, x[n].size), (y[n] - x[n]).ravel())
        want_dc = -c[n] - (y[n] - x[n]) * np.float32(1 / (cfg.lr * 3))
        np.testing.assert_allclose(
            site.read_delta(PREFIX + n, 0, x[n].size), want_dc.ravel(), rtol=1e-6
        )
        np.testing.assert_allclose(site.control_variates()[n], want_dc, rtol=1e-6)


def test_the_control_variates_survive_a_restart_bit_for_bit(tmp_path: Path) -> None:
    site = _site(tmp_path)
    rng = np.random.default_rng(1)
    c = {n: rng.normal(size=a.shape).astype(np.float32) for n, a in site.inner.get_scope().items()}
    _round(site, c, tmp_path)
    before = site.control_variates()
    assert (tmp_path / STATE_FILE).is_file()
    again = _site(tmp_path)  # a new process over the same state directory
    after = again.control_variates()
    assert {n: a.tobytes() for n, a in after.items()} == {n: a.tobytes() for n, a in before.items()}
    assert any(a.any() for a in after.values())


def test_a_state_file_of_another_scope_is_refused(tmp_path: Path) -> None:
    _round(
        _site(tmp_path),
        {"t000": np.zeros((40, 8), np.float32), "t001": np.zeros(8, np.float32)},
        tmp_path,
    )
    other = dict(EXP, backend={"name": "numpy", "shapes": [[3]], "lr": 0.1})
    with pytest.raises(ValueError, match="another scope's control variates"):
        build_backend(
            parse_config(other), site_id="site-0", data=SiteData(None), state_dir=tmp_path
        )


@pytest.mark.parametrize("half", [BLOCK_ELEMS // 2, BLOCK_ELEMS + 7])
def test_the_fold_treats_each_half_by_its_own_rule(tmp_path: Path, half: int) -> None:
    """x moves by the weighted mean; c by |S|/N of it, whether or not the boundary falls
    inside a block."""
    rng = np.random.default_rng(2)
    deltas = {s: rng.normal(size=2 * half).astype(np.float32) for s in ("a", "b")}
    spools = []
    for s, d in deltas.items():
        f32_to_bf16_bits(d).tofile(tmp_path / s)
        spools.append(SpooledUpdate(s, tmp_path / s, {"a": 1.0, "b": 3.0}[s]))
    master = np.zeros(2 * half, np.float32)
    strategy = build_strategy(ScaffoldConfig(server_lr=0.5), StrategyContext(num_sites=4))
    aggregate(master, spools, strategy, {}, 1)
    from dvla.common.tensors import bf16_bits_to_f32

    bf = {s: bf16_bits_to_f32(f32_to_bf16_bits(d)).astype(np.float64) for s, d in deltas.items()}
    mean = 0.25 * bf["a"] + 0.75 * bf["b"]
    np.testing.assert_allclose(master[:half], 0.5 * mean[:half], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(master[half:], 2 / 4 * mean[half:], rtol=1e-5, atol=1e-7)


def test_the_plan_counts_the_control_variates_on_the_wire() -> None:
    from dvla.experiment.plan import make_plan

    plan = make_plan(parse_config(EXP))
    assert plan.scope_params == 2 * (40 * 8 + 8)
    assert plan.payload_bytes == 2 * plan.scope_params
