"""The accountant's epsilon against an independent computation written here: the RDP of
the Poisson-subsampled Gaussian at integer orders by the binomial expansion (Mironov,
Talwar and Zhang, 2019, Sec. 3.3), converted to (epsilon, delta) as dp-accounting's RDP
accountant converts it (Canonne, Kamath and Steinke 2020, Prop. 12 / Asoodeh et al.)."""

from __future__ import annotations

import math

import pytest

from dvla.common.accounting import (
    RDP_ORDERS,
    Accountant,
    central_accountant,
    planned_epsilon,
    site_accountant,
)
from dvla.common.config import PrivacyConfig
from tests.dp_reference import ORDERS
from tests.dp_reference import epsilon as _epsilon


@pytest.mark.parametrize(
    ("rates", "sigma", "delta"),
    [
        ([0.5] * 3, 1.0, 1e-5),
        ([0.1] * 20, 1.5, 1e-3),
        ([0.02] * 50, 0.8, 1e-5),
        ([1.0] * 5, 2.0, 1e-5),
        ([1.0], 0.7, 1e-2),
        ([0.5, 1.0, 0.25, 0.5], 1.2, 1e-4),  # a pool that changed size between rounds
    ],
)
def test_rdp_epsilon_matches_the_binomial_expansion(
    rates: list[float], sigma: float, delta: float
) -> None:
    acc = Accountant(sigma, delta, "rdp")
    for q in rates:
        acc.compose(q)
    want = _epsilon(rates, sigma, delta)
    assert want > 0
    assert acc.epsilon() == pytest.approx(want, rel=1e-6)


def test_epsilon_grows_per_round_and_epsilon_if_charges_nothing() -> None:
    acc = Accountant(1.0, 1e-5)
    seen: list[float] = []
    for _ in range(4):
        ahead = acc.epsilon_if(0.5)
        assert acc.rates == [0.5] * len(seen)
        acc.compose(0.5)
        assert acc.epsilon() == pytest.approx(ahead, rel=1e-12)
        seen.append(acc.epsilon())
    assert seen == sorted(seen) and len(set(seen)) == 4
    again = Accountant.from_rates(1.0, 1e-5, "rdp", acc.rates)
    assert again.epsilon() == acc.epsilon()


def test_subsampling_amplifies() -> None:
    full, half = Accountant(1.0, 1e-5), Accountant(1.0, 1e-5)
    full.compose(1.0)
    half.compose(0.5)
    assert half.epsilon() < full.epsilon()


def test_pld_is_tighter_than_rdp_and_close() -> None:
    rdp, pld = Accountant(1.0, 1e-5, "rdp"), Accountant(1.0, 1e-5, "pld")
    for _ in range(10):
        rdp.compose(0.5)
        pld.compose(0.5)
    assert 0.7 * rdp.epsilon() < pld.epsilon() <= rdp.epsilon()


def test_no_noise_is_infinite_epsilon_and_no_round_is_zero() -> None:
    acc = Accountant(0.0, 1e-5)
    assert acc.epsilon() == 0.0
    acc.compose(1.0)
    assert acc.epsilon() == math.inf
    assert acc.epsilon_if(0.5) == math.inf


def test_bad_arguments_say_what_is_valid() -> None:
    with pytest.raises(ValueError, match="0 < delta < 1"):
        Accountant(1.0, 0.0)
    with pytest.raises(ValueError, match="valid are rdp, pld"):
        Accountant(1.0, 1e-5, "gdp")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"in \(0, 1\]"):
        Accountant(1.0, 1e-5).compose(0.0)


def _privacy(**kw: object) -> PrivacyConfig:
    base: dict[str, object] = {
        "mechanism": "gaussian",
        "clip_norm": 1.0,
        "noise_multiplier": 1.1,
        "target_delta": 1e-5,
    }
    return PrivacyConfig.model_validate({**base, **kw})


def test_planned_epsilon_is_the_accountants_after_each_round() -> None:
    p = _privacy()
    plan = planned_epsilon(p, [0.5] * 3)
    assert plan == [central_accountant(p, [0.5] * (i + 1)).epsilon() for i in range(3)]
    assert plan[-1] == pytest.approx(_epsilon([0.5] * 3, 1.1, 1e-5), rel=1e-6)


def test_a_local_dp_site_pays_sigma_over_two_each_round_unsampled() -> None:
    p = _privacy(mode="local", noise_multiplier=4.0)
    assert site_accountant(p, 3).epsilon() == pytest.approx(
        _epsilon([1.0] * 3, 2.0, 1e-5), rel=1e-6
    )
    # The dry run ignores the draw under local DP: the site knows it was drawn.
    assert planned_epsilon(p, [0.5] * 3)[-1] == site_accountant(p, 3).epsilon()


def test_the_dry_run_prints_the_planned_epsilon_and_the_round_past_the_budget() -> None:
    from dvla.common.config import parse_config
    from dvla.experiment.plan import privacy_text
    from tests.component.conftest import base_config

    cfg = base_config(rounds=12, fraction_fit=0.5)
    cfg["data"]["partitioning"]["num_clients"] = 10
    cfg["privacy"] = {
        "mechanism": "gaussian",
        "clip_norm": 1.0,
        "noise_multiplier": 1.0,
        "target_delta": 1e-3,
        "target_epsilon": 5.0,
    }
    p = parse_config(cfg).privacy
    eps = [central_accountant(p, [0.5] * r).epsilon() for r in range(1, 13)]
    past = next(r for r, e in enumerate(eps, start=1) if e > 5.0)
    text = privacy_text(parse_config(cfg))
    assert f"epsilon {eps[-1]:.4g} at delta 0.001 after 12 rounds (sampling rate 0.5)" in text
    assert f"round {past} would pass it, the run stops after round {past - 1}" in text


def test_the_reference_uses_the_accountants_orders() -> None:
    assert tuple(RDP_ORDERS) == ORDERS
