"""Every built-in strategy against Flower's own implementation (flwr.server.strategy).

The same round inputs (5 sites with unequal sample counts, 4 rounds, a few thousand
parameters) go through our server's fold (``server/aggregate.py aggregate`` over spooled
bf16 deltas, the strategy built from its config through the plugin registry) and through
the Flower strategy's ``aggregate_fit`` (FitRes from ndarrays, each site's parameters =
Flower's last global model + the site's delta). The deltas are bf16 values, so the wire
loses nothing and both sides fold the same numbers; Flower computes in float64 here, so
what is left is our float32 rounding. A result from a Flower-based study then compares
with ours, except where a convention differs, which is asserted as documented: FedAdam
without bias correction (our default, Reddi et al.'s Algorithm 2) against Flower's
bias-corrected FedAdam.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    PluginConfig,
    TrimmedMeanConfig,
)
from dvla.common.plugins import registry
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits
from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy

fl = pytest.importorskip("flwr", reason="Flower is the .[flower] extra (make install has it)")
from flwr.common import (  # noqa: E402
    Code,
    FitRes,
    Status,
    ndarrays_to_parameters,
    parameters_to_ndarrays,
)
from flwr.server import strategy as flwr_strategy  # noqa: E402

NUMEL = 3000
ROUNDS = 4
SAMPLES = {"site-0": 120, "site-1": 45, "site-2": 300, "site-3": 7, "site-4": 81}
RTOL = 1e-6


def _bf16(x: np.ndarray) -> np.ndarray:
    """``x`` rounded to the nearest bf16 value, as float32: the wire carries it exactly."""
    return bf16_bits_to_f32(f32_to_bf16_bits(x.astype(np.float32)))


def _inputs() -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """The initial master and each round's per-site deltas: a drift of each site's own
    plus noise, so weights, medians and trims all matter."""
    rng = np.random.default_rng(25)
    master = (0.05 * rng.standard_normal(NUMEL)).astype(np.float32)
    drift = {s: 0.01 * rng.standard_normal(NUMEL) for s in SAMPLES}
    rounds = [
        {s: _bf16(drift[s] + 0.01 * rng.standard_normal(NUMEL)) for s in SAMPLES}
        for _ in range(ROUNDS)
    ]
    return master, rounds


def _spool(tmp: Path, r: int, deltas: dict[str, np.ndarray]) -> list[SpooledUpdate]:
    """Round ``r``'s deltas as the server spools them: raw bf16, weighted by n_k."""
    (tmp / f"round-{r}").mkdir(parents=True)
    out = []
    for site, d in deltas.items():
        path = tmp / f"round-{r}" / f"{site}.bin"
        f32_to_bf16_bits(d).tofile(path)
        out.append(SpooledUpdate(site, path, SAMPLES[site]))
    return out


def _ours(
    cfg: PluginConfig, tmp: Path, restart_at: int | None = None, scalars: bool = True
) -> list[np.ndarray]:
    """The master after each round, folded by the server's own path; ``restart_at``: the
    round before which the strategy is rebuilt (from its checkpointed scalars, unless
    ``scalars`` is false)."""
    master0, rounds = _inputs()
    strategy = build_strategy(cfg)
    master = master0.copy()
    state = {name: np.zeros(NUMEL, np.float32) for name in strategy.state_names}
    out = []
    for r, deltas in enumerate(rounds, start=1):
        if r == restart_at:
            saved = strategy.scalar_state() if scalars else {}
            strategy = build_strategy(cfg)
            strategy.load_scalar_state(saved)
        aggregate(master, _spool(tmp, r, deltas), strategy, state, r)
        out.append(master.astype(np.float64))
    return out


def _fit_res(params: np.ndarray, num_examples: int) -> FitRes:
    return FitRes(
        status=Status(code=Code.OK, message=""),
        parameters=ndarrays_to_parameters([params]),
        num_examples=num_examples,
        metrics={},
    )


def _flower(make: Callable[[Any], Any]) -> list[np.ndarray]:
    """The global model after each round of the Flower strategy ``make(initial)`` builds,
    in float64 (each site's parameters are exactly Flower's global + its bf16 delta)."""
    master0, rounds = _inputs()
    glob = master0.astype(np.float64)
    strat = make(ndarrays_to_parameters([glob]))
    out = []
    for r, deltas in enumerate(rounds, start=1):
        # aggregate_fit never reads the ClientProxy: None stands in for one.
        results = [(None, _fit_res(glob + d, SAMPLES[s])) for s, d in deltas.items()]
        params, _ = strat.aggregate_fit(r, results, [])
        (glob,) = parameters_to_ndarrays(params)
        glob = glob.astype(np.float64)
        out.append(glob)
    return out


@dataclass(frozen=True)
class Case:
    ours: PluginConfig
    flower: Callable[[Any], Any]


CASES = {
    "fedavg": Case(FedAvgConfig(), lambda p: flwr_strategy.FedAvg()),
    "fedprox": Case(FedProxConfig(mu=0.01), lambda p: flwr_strategy.FedProx(proximal_mu=0.01)),
    "fedavgm": Case(
        FedAvgMConfig(server_lr=0.7, momentum=0.9),
        lambda p: flwr_strategy.FedAvgM(
            initial_parameters=p, server_learning_rate=0.7, server_momentum=0.9
        ),
    ),
    "fedadam": Case(
        FedAdamConfig(lr=0.01, beta1=0.9, beta2=0.99, tau=1e-3, bias_correction=True),
        lambda p: flwr_strategy.FedAdam(
            initial_parameters=p, eta=0.01, beta_1=0.9, beta_2=0.99, tau=1e-3
        ),
    ),
    "fedyogi": Case(
        FedYogiConfig(lr=0.01, beta1=0.9, beta2=0.99, tau=1e-3),
        lambda p: flwr_strategy.FedYogi(
            initial_parameters=p, eta=0.01, beta_1=0.9, beta_2=0.99, tau=1e-3
        ),
    ),
    # Flower's FedAdagrad fixes beta1 at 0 (m is the round's delta); beta2 is unused.
    "fedadagrad": Case(
        FedAdagradConfig(lr=0.01, beta1=0.0, tau=1e-3),
        lambda p: flwr_strategy.FedAdagrad(initial_parameters=p, eta=0.01, tau=1e-3),
    ),
    "median": Case(MedianConfig(), lambda p: flwr_strategy.FedMedian()),
    # beta 0.2 of 5 sites trims one update at each end, in both.
    "trimmed_mean": Case(
        TrimmedMeanConfig(beta=0.2), lambda p: flwr_strategy.FedTrimmedAvg(beta=0.2)
    ),
}


def _half_ulp(master: np.ndarray) -> np.ndarray:
    """How far the float32 master may sit from any value it stores: half an ulp."""
    return 0.5 * np.spacing(np.abs(master).astype(np.float32)).astype(np.float64)


def _assert_step(prev: np.ndarray, got: np.ndarray, want: np.ndarray, what: str) -> None:
    """Our round's step (``got - prev``, our float32 masters) is Flower's step ``want`` to
    RTOL of its largest element, once the master's own rounding (half an ulp of ``got``:
    a step of 1e-2 onto a weight of 0.2 keeps 1e-6 of it, no better) is allowed for."""
    scale = float(np.max(np.abs(want)))
    assert scale > 0, f"{what}: Flower's step is zero"
    err = np.abs((got - prev) - want) - _half_ulp(got)
    worst = float(np.max(err))
    assert worst <= RTOL * scale, (
        f"{what}: |ours - Flower's| exceeds the master's rounding by {worst:.3g}, "
        f"more than {RTOL:g} of the step ({scale:.3g})"
    )


def test_every_built_in_strategy_has_a_flower_comparison() -> None:
    built_in = {p.name for p in registry().of("strategy") if p.distribution == "decent-vla"}
    assert built_in == set(CASES), "a built-in strategy without a comparison with Flower's"


@pytest.mark.parametrize("name", list(CASES))
def test_strategy_matches_flower_over_four_rounds(name: str, tmp_path: Path) -> None:
    case = CASES[name]
    ours, theirs = _ours(case.ours, tmp_path), _flower(case.flower)
    start = _inputs()[0].astype(np.float64)
    ours_prev, theirs_prev = start, start
    for r, (got, want) in enumerate(zip(ours, theirs, strict=True), start=1):
        _assert_step(ours_prev, got, want - theirs_prev, f"{name} round {r}")
        ours_prev, theirs_prev = got, want
    # And the masters themselves, after the last round: each round's rounding adds up.
    scale = float(np.max(np.abs(theirs[-1] - start)))
    err = np.abs(ours[-1] - theirs[-1]) - ROUNDS * _half_ulp(ours[-1])
    assert float(np.max(err)) <= ROUNDS * RTOL * scale


def test_fedadam_without_bias_correction_steps_the_documented_ratio_further(
    tmp_path: Path,
) -> None:
    """Our default FedAdam (no correction) takes (1 - beta1^(t+1)) / sqrt(1 - beta2^(t+1))
    times Flower's step in round t: 1.35, 1.57, 1.73, 1.85 at beta1 0.9, beta2 0.99 (the
    moments are the same: both fold the same deltas)."""
    plain = FedAdamConfig(lr=0.01, beta1=0.9, beta2=0.99, tau=1e-3)
    assert plain.bias_correction is False  # the default
    ours, theirs = _ours(plain, tmp_path), _flower(CASES["fedadam"].flower)
    start = _inputs()[0].astype(np.float64)
    documented = [1.35, 1.57, 1.73, 1.85]
    ratios = []
    ours_prev, theirs_prev = start, start
    for r, (got, want) in enumerate(zip(ours, theirs, strict=True), start=1):
        ratio = (1 - 0.9 ** (r + 1)) / (1 - 0.99 ** (r + 1)) ** 0.5
        assert ratio == pytest.approx(documented[r - 1], abs=0.005)
        their_step = want - theirs_prev
        _assert_step(ours_prev, got, their_step * ratio, f"fedadam round {r}, x {ratio:.4f}")
        ratios.append(float(np.linalg.norm(got - ours_prev) / np.linalg.norm(their_step)))
        ours_prev, theirs_prev = got, want
    assert ratios == pytest.approx(documented, abs=0.005)
    assert np.mean(ratios) == pytest.approx(1.6, abs=0.05)  # "over 4 rounds, 1.6x"


def test_bias_correction_is_fedadams_and_left_out_of_the_dump_when_off() -> None:
    # Off, the dump (and so an existing experiment's hash) is what it was before the key.
    assert "bias_correction" not in FedAdamConfig().model_dump(mode="json")
    assert FedAdamConfig(bias_correction=True).model_dump(mode="json")["bias_correction"]
    with pytest.raises(ValueError, match="bias_correction"):
        FedYogiConfig.model_validate({"name": "fedyogi", "bias_correction": True})


def test_bias_corrected_fedadam_resumes_at_its_own_round(tmp_path: Path) -> None:
    """A server restarted after round 2 corrects round 3 as round 3 (``rounds`` is in
    the checkpoint's scalars), so the master is bit-identical to an unbroken run."""
    cfg = CASES["fedadam"].ours
    unbroken = _ours(cfg, tmp_path / "unbroken")
    restarted = _ours(cfg, tmp_path / "restarted", restart_at=3)
    assert np.array_equal(restarted[-1], unbroken[-1])
    # Without its scalars the fresh strategy corrects round 3 as round 1: another master.
    forgot = _ours(cfg, tmp_path / "forgot", restart_at=3, scalars=False)
    assert not np.allclose(forgot[-1], unbroken[-1], rtol=0, atol=1e-5)
