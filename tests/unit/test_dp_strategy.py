"""Central DP's strategy wrapper (server/privacy.py) and the site's stage
(client/privacy.py), folded through the real aggregation."""

from __future__ import annotations

import math
import stat
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvla.client.backend import TrainPlan
from dvla.client.backends.numpy_backend import NumpyBackend
from dvla.client.privacy import SiteStage, charge_upload, install_stage, site_seed
from dvla.client.scope_stream import ScopeStream
from dvla.common.accounting import central_accountant, site_accountant
from dvla.common.config import NumpyBackendConfig, PrivacyConfig, parse_config
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.aggregate import SpooledUpdate, aggregate, fold_is_finite
from dvla.server.privacy import DPStrategy, noise_key, update_noise_multiplier
from dvla.server.strategies.fedavg import FedAvg
from tests.component.conftest import base_config

KEY = bytes(range(32))


def _privacy(**kw: object) -> PrivacyConfig:
    base: dict[str, object] = {
        "mechanism": "gaussian",
        "clip_norm": 1.0,
        "noise_multiplier": 1.0,
        "target_delta": 1e-5,
    }
    return PrivacyConfig.model_validate({**base, **kw})


def _spool(tmp_path: Path, deltas: list[np.ndarray]) -> list[SpooledUpdate]:
    out = []
    for i, d in enumerate(deltas):
        p = tmp_path / f"site-{i}.bin"
        p.write_bytes(f32_to_bf16_bits(d.astype(np.float32)).tobytes())
        out.append(SpooledUpdate(f"site-{i}", p, 1.0))  # uniform, as the coordinator weighs
    return out


def _fold(dp: DPStrategy, updates: list[SpooledUpdate], numel: int, round: int) -> np.ndarray:
    master = np.zeros(numel, np.float32)
    aggregate(master, updates, dp, {}, round, dp.server_clip)
    return master


def test_the_noise_std_is_sigma_c_over_n(tmp_path: Path) -> None:
    numel, n = 1 << 18, 4
    dp = DPStrategy(FedAvg(), _privacy(noise_multiplier=1.5, clip_norm=2.0), KEY)
    master = _fold(dp, _spool(tmp_path, [np.zeros(numel)] * n), numel, round=1)
    assert master.dtype == np.float32
    assert float(master.std()) == pytest.approx(1.5 * 2.0 / n, rel=0.02)
    assert abs(float(master.mean())) < 0.01 * 1.5 * 2.0 / n


def test_a_refold_of_the_round_releases_the_same_master(tmp_path: Path) -> None:
    numel = 200_000  # past one fold block: every block's noise is its own
    ups = _spool(tmp_path, [np.full(numel, 0.01), np.full(numel, -0.02)])
    dp = DPStrategy(FedAvg(), _privacy(), KEY)
    first = _fold(dp, ups, numel, round=3)
    assert fold_is_finite(np.zeros(numel, np.float32), ups, dp, {}, 3, dp.server_clip)
    again = _fold(DPStrategy(FedAvg(), _privacy(), KEY), ups, numel, round=3)
    np.testing.assert_array_equal(first, again)
    other_round = _fold(dp, ups, numel, round=4)
    other_key = _fold(DPStrategy(FedAvg(), _privacy(), bytes(32)), ups, numel, round=3)
    assert not np.array_equal(first, other_round) and not np.array_equal(first, other_key)


def test_updates_are_clipped_to_c_and_averaged_uniformly(tmp_path: Path) -> None:
    numel = 4096
    big, small = np.full(numel, 1.0), np.full(numel, 0.25 / 64)  # norms 64 and 0.25
    dp = DPStrategy(FedAvg(), _privacy(noise_multiplier=0.0), KEY)
    assert dp.uniform and dp.server_clip == 1.0
    got = _fold(dp, _spool(tmp_path, [big, small]), numel, round=1)
    want = (big / 64 + small) / 2  # clipped to norm 1, weights 1/2 whatever the samples
    np.testing.assert_allclose(got, want.astype(np.float32), rtol=1e-2)


def test_adaptive_clipping_moves_toward_the_quantile() -> None:
    clip = {"target_quantile": 0.5, "learning_rate": 0.5, "count_noise_multiplier": 1.0}
    p = _privacy(adaptive_clipping=clip, clip_norm=1.0, noise_multiplier=0.8)
    grow = DPStrategy(FedAvg(), p, KEY)
    for r in range(1, 6):
        grow.finish_round(r, 20, 20, [10.0] * 20)  # every update past C: b ~ 0
    assert grow.clip_norm > math.exp(0.5 * 0.4 * 5) * 0.9
    shrink = DPStrategy(FedAvg(), p, KEY)
    for r in range(1, 6):
        shrink.finish_round(r, 20, 20, [1e-3] * 20)  # every update within C: b ~ 1
    assert shrink.clip_norm < 1.0 * math.exp(-0.5 * 0.4 * 5) * 1.1
    # The count's noise takes its share: the update's is raised to keep sigma the round's.
    assert update_noise_multiplier(p) == pytest.approx((0.8**-2 - 2.0**-2) ** -0.5)


def test_the_round_row_and_the_scalars_resume() -> None:
    dp = DPStrategy(FedAvg(), _privacy(), KEY)
    row = dp.finish_round(1, 2, 4, None)
    assert row["sampling_rate"] == 0.5 and row["clip_norm"] == 1.0
    assert row["epsilon"] == central_accountant(_privacy(), [0.5]).epsilon()
    saved = dp.scalar_state()
    restarted = DPStrategy(FedAvg(), _privacy(), KEY)
    restarted.load_scalar_state(saved)
    assert restarted.accountant.rates == [0.5]
    assert restarted.accountant.epsilon() == row["epsilon"]


def test_the_budget_refuses_the_round_that_would_pass_it() -> None:
    p = _privacy(target_epsilon=10.0)
    dp = DPStrategy(FedAvg(), p, KEY)
    rounds = 0
    while dp.budget_refusal(1.0) is None:
        dp.finish_round(rounds + 1, 2, 2, None)
        rounds += 1
    assert central_accountant(p, [1.0] * rounds).epsilon() <= 10.0
    assert central_accountant(p, [1.0] * (rounds + 1)).epsilon() > 10.0
    assert "privacy.target_epsilon 10" in (dp.budget_refusal(1.0) or "")


def test_the_noise_key_is_created_once_and_private(tmp_path: Path) -> None:
    key = noise_key(tmp_path)
    assert len(key) == 32 and noise_key(tmp_path) == key
    mode = (tmp_path / "privacy" / "noise.key").stat().st_mode
    assert stat.S_IMODE(mode) == 0o600


def test_the_site_stage_clips_and_noises_the_same_in_any_chunk_order() -> None:
    delta = np.full(50_000, 0.1, np.float32)  # norm 22.4
    one = SiteStage(1.0, 0.5, seed=7)
    assert one.prepare([delta[:20_000], delta[20_000:]]) == pytest.approx(math.sqrt(500), 1e-6)
    whole = delta.copy()
    one.apply(whole, 0)
    two = SiteStage(1.0, 0.5, seed=7)
    two.prepare([delta])
    pieces = [(s, delta[s : s + 3000].copy()) for s in range(0, delta.size, 3000)]
    for s, x in reversed(pieces):
        two.apply(x, s)
    np.testing.assert_array_equal(np.concatenate([x for _, x in pieces]), whole)
    noise = whole - delta / np.float32(math.sqrt(500))
    assert float(noise.std()) == pytest.approx(0.5, rel=0.03)


def test_the_stage_each_mode_asks_of_a_site() -> None:
    def exp(**privacy: object) -> object:
        cfg = base_config()
        cfg["data"]["partitioning"]["num_clients"] = 4
        cfg["privacy"] = {
            "mechanism": "gaussian",
            "clip_norm": 2.0,
            "noise_multiplier": 1.0,
            "target_delta": 1e-5,
            **privacy,
        }
        return parse_config(cfg)

    local = SiteStage.for_experiment(exp(mode="local"), 1, 4, seed=1)  # type: ignore[arg-type]
    assert local is not None and (local.clip_norm, local.noise_std) == (2.0, 2.0)
    assert SiteStage.for_experiment(exp(), 1, 4, seed=1) is None  # type: ignore[arg-type]


def test_a_local_dp_site_charges_each_round_once(tmp_path: Path) -> None:
    cfg = base_config()
    cfg["privacy"] = {
        "mechanism": "gaussian",
        "mode": "local",
        "clip_norm": 1.0,
        "noise_multiplier": 2.0,
        "target_delta": 1e-5,
    }
    exp = parse_config(cfg)
    assert charge_upload(exp, tmp_path, 1) == site_accountant(exp.privacy, 1).epsilon()
    assert charge_upload(exp, tmp_path, 1) == site_accountant(exp.privacy, 1).epsilon()
    assert charge_upload(exp, tmp_path, 2) == site_accountant(exp.privacy, 2).epsilon()


def test_secure_aggregation_stages_share_the_noise_or_only_clip() -> None:
    def exp(noise: str) -> Any:
        cfg = base_config()
        cfg["privacy"] = {
            "mechanism": "gaussian",
            "clip_norm": 2.0,
            "noise_multiplier": 1.0,
            "target_delta": 1e-5,
            "secure_aggregation": {"noise": noise},
        }
        return parse_config(cfg)

    shared = SiteStage.for_experiment(exp("distributed"), 1, 4, seed=1)
    assert shared is not None and shared.noise_std == pytest.approx(2.0 / 2)  # sigma C / sqrt(K)
    clip_only = SiteStage.for_experiment(exp("central"), 1, 4, seed=1)
    assert clip_only is not None and (clip_only.clip_norm, clip_only.noise_std) == (2.0, 0.0)


def test_a_local_dp_site_casts_its_delta_clipped_and_noised(tmp_path: Path) -> None:
    cfg = base_config()
    cfg["privacy"] = {
        "mechanism": "gaussian",
        "mode": "local",
        "clip_norm": 0.01,
        "noise_multiplier": 0.5,
        "target_delta": 1e-5,
    }
    exp = parse_config(cfg)
    b = NumpyBackend(
        NumpyBackendConfig(name="numpy", shapes=[[7, 3], [0], [40]], lr=0.3), site_id="s"
    )
    b.train(TrainPlan(1, local_steps=3))
    m = b.manifest()
    s = ScopeStream(m, b, 40)
    raw = np.concatenate([b.read_delta(t.name, 0, t.numel) for t in m.tensors if t.numel])
    got = install_stage(exp, s, b.read_delta, tmp_path, round=1)
    assert got == {"ldp_epsilon": site_accountant(exp.privacy, 1).epsilon()}
    assert s.delta_stage is not None
    cast = b"".join(bytes(s.delta_chunk(q)) for q in reversed(range(-(-m.numel // 20))))
    chunks = [bytes(s.delta_chunk(q)) for q in range(-(-m.numel // 20))]
    assert b"".join(reversed(chunks)) == cast  # the same noise, whatever the order
    stage = SiteStage(0.01, 0.5 * 0.01, seed=site_seed(tmp_path, 1))
    assert stage.prepare([raw]) > 0.01 and stage.factor < 1  # clipped
    want = raw.astype(np.float32).copy()
    stage.apply(want, 0)
    assert b"".join(chunks) == f32_to_bf16_bits(want).tobytes()
    # Central DP without secure aggregation: the server privatizes, the site casts as is.
    assert install_stage(parse_config(base_config()), s, b.read_delta, tmp_path, 2) == {}
    assert s.delta_stage is None
