"""The offline validation metric: held-out loss per site (its rows in rounds.jsonl, through
real daemons: tests/loopback/test_paper_standins.py)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from dvla.client.backend import TrainPlan
from dvla.client.backends import SiteData, build_backend
from tests.lerobot.helpers import make_exp

pytestmark = [pytest.mark.lerobot]

TRAIN, VAL = [0, 1, 3, 4], [2, 5]  # tasks 0 and 1; one held-out episode of each


def _backend(tiny_policies, synthetic_dataset, tmp: Path, policy: str, val=VAL):  # type: ignore[no-untyped-def]
    exp = make_exp(
        tiny_policies(policy), synthetic_dataset, policy, rounds=2, local_steps=2, batch_size=2
    )
    data = SiteData(source=None, episodes=TRAIN, val_episodes=val)
    return build_backend(exp, site_id="site-0", data=data, state_dir=tmp)


@pytest.mark.parametrize("policy", ["smolvla", "pi05", "groot"])
def test_val_metrics_are_finite_and_deterministic(
    tiny_policies,
    synthetic_dataset,  # type: ignore[no-untyped-def]
    tmp_path: Path,
    policy: str,
) -> None:
    backend = _backend(tiny_policies, synthetic_dataset, tmp_path, policy)
    first, again = backend.validate(), backend.validate()
    assert set(first) == {"val_loss", "val_action_mse"}
    assert all(math.isfinite(v) and v >= 0 for v in first.values())
    assert first == again  # same weights, same number
    metrics = backend.train(TrainPlan(round=1, local_steps=2)).metrics
    assert math.isfinite(metrics["val_loss"]) and math.isfinite(metrics["val_action_mse"])
    assert metrics["val_loss"] != first["val_loss"]  # measured after the round's steps


def test_validation_leaves_the_training_stream_alone(
    tiny_policies,
    synthetic_dataset,  # type: ignore[no-untyped-def]
    tmp_path: Path,
) -> None:
    # The val metric draws its noise from its own seed inside fork_rng: a run with a
    # hold-out trains bit-identically to one without.
    with_val = _backend(tiny_policies, synthetic_dataset, tmp_path / "a", "smolvla")
    without = _backend(tiny_policies, synthetic_dataset, tmp_path / "b", "smolvla", val=None)
    assert without.validate() == {}
    for r in (1, 2):
        a = with_val.train(TrainPlan(round=r, local_steps=2))
        b = without.train(TrainPlan(round=r, local_steps=2))
        assert a.metrics["train_loss"] == b.metrics["train_loss"]
        assert "val_loss" in a.metrics and "val_loss" not in b.metrics
