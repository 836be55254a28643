"""The lerobot backend against the PolicyBackend contract, on tiny real policies.

Every test builds real lerobot policies (tiny VLM configs, random weights) and trains on a
real LeRobotDataset; nothing is mocked.
"""

from __future__ import annotations

import numpy as np
import pytest

from dvla.client.backend import PolicyBackend, TrainPlan
from tests.lerobot.helpers import make_backend, make_exp, params_by_name, perturbed

pytestmark = pytest.mark.lerobot

POLICIES = ["smolvla", "pi05", "groot"]


@pytest.fixture(params=POLICIES)
def policy(request) -> str:
    return request.param


def _backend(tiny_policies, synthetic_dataset, tmp_path, policy, scope="full", **kw):
    exp = make_exp(tiny_policies(policy), synthetic_dataset, policy, scope, **kw)
    return make_backend(exp, tmp_path / "state")


def test_delta_holds_exactly_the_scope(tiny_policies, synthetic_dataset, tmp_path, policy):
    b = _backend(tiny_policies, synthetic_dataset, tmp_path, policy)
    assert isinstance(b, PolicyBackend)
    assert b.name == f"lerobot/{policy}" and b.supports_proximal
    manifest = b.manifest()
    trainable = {n for n, p in b.policy.named_parameters() if p.requires_grad}
    assert [s.name for s in manifest.tensors] == [
        n for n, _ in b.policy.named_parameters() if n in trainable
    ]
    res = b.train(TrainPlan(round=0, local_steps=2))
    assert list(res.delta) == [s.name for s in manifest.tensors]
    for spec in manifest.tensors:
        assert res.delta[spec.name].dtype == np.float32
        assert res.delta[spec.name].shape == spec.shape
    moved = sum(bool(np.any(d != 0)) for d in res.delta.values())
    assert moved > 0.5 * len(manifest)  # most scope tensors train
    # The FedAvg weight n_k is the shard (6 episodes of 20 frames), not the frames drawn.
    assert (res.num_samples, res.num_episodes) == (6 * 20, 6) == (b.num_train_samples(), 6)
    assert 1 <= res.metrics["episodes_seen"] <= 6
    assert set(res.metrics) >= {"train_loss", "steps_per_s", "grad_norm"}
    shard = b.shard()
    assert (shard.num_episodes, shard.num_frames) == (6, 120)
    assert shard.features["observation.state"] == (8,) and shard.features["action"] == (7,)


def _held_out_loss(backend) -> float:
    """Loss on fixed frames with fixed flow-matching noise (seeded), in eval mode."""
    import torch
    from lerobot.utils.collate import lerobot_collate_fn

    batch = lerobot_collate_fn([backend.dataset[i] for i in range(0, 120, 15)])
    backend.policy.eval()
    losses = []
    with torch.no_grad():
        for seed in range(3):
            torch.manual_seed(seed)
            loss, _ = backend.policy.forward(backend.preprocessor(dict(batch)))
            losses.append(float(loss))
    return float(np.mean(losses))


def test_training_reduces_the_loss(tiny_policies, synthetic_dataset, tmp_path, policy):
    b = _backend(tiny_policies, synthetic_dataset, tmp_path, policy, rounds=4, local_steps=8)
    before = _held_out_loss(b)
    scope = b.get_scope()
    train_losses = []
    for r in range(4):
        b.set_scope(scope)
        res = b.train(TrainPlan(round=r, local_steps=8))
        scope = {k: scope[k] + res.delta[k] for k in scope}
        train_losses.append(res.metrics["train_loss"])
    assert all(np.isfinite(train_losses))
    after = _held_out_loss(b)
    # GR00T's flow-matching time is Beta-skewed towards pure noise and its tiny backbone is
    # frozen and random, so 32 steps move its loss by ~1% (deterministic, seeded); the VLM
    # policies train end to end and drop by more than 10%.
    factor = 0.995 if policy == "groot" else 0.9
    assert after < factor * before, (before, after, train_losses)


def test_set_scope_and_delta_are_exact(tiny_policies, synthetic_dataset, tmp_path, policy):
    b = _backend(tiny_policies, synthetic_dataset, tmp_path, policy)
    g = perturbed(b.get_scope(), seed=1)
    b.set_scope(g)
    got = b.get_scope()
    assert all(np.array_equal(got[k], g[k]) for k in g)  # float32 sites hold it exactly
    res = b.train(TrainPlan(round=0, local_steps=2))
    local = b.get_scope()
    for k in g:
        np.testing.assert_array_equal(res.delta[k], local[k] - g[k])
        np.testing.assert_array_equal(got[k], g[k])  # get_scope returned copies


def test_set_scope_rejects_a_wrong_scope(tiny_policies, synthetic_dataset, tmp_path):
    b = _backend(tiny_policies, synthetic_dataset, tmp_path, "smolvla")
    g = b.get_scope()
    first = next(iter(g))
    with pytest.raises(KeyError, match="lacks 1 scope tensor"):
        b.set_scope({k: v for k, v in g.items() if k != first})
    with pytest.raises(ValueError, match="has shape"):
        b.set_scope({**g, first: np.zeros((3, 3), np.float32)})


@pytest.mark.parametrize("scope", ["action_head", "backbone"])
def test_personal_part_is_kept_and_restored(
    tiny_policies, synthetic_dataset, tmp_path, policy, scope
):
    b = _backend(tiny_policies, synthetic_dataset, tmp_path, policy, scope)
    personal = list(b.layout.personal)
    assert personal, "a partial scope leaves the rest of the model personal"
    assert not set(personal) & set(b.layout.scope)
    b.train(TrainPlan(round=0, local_steps=3))
    trained = params_by_name(b, personal)
    b.set_scope(perturbed(b.get_scope(), seed=2))
    after = params_by_name(b, personal)
    assert all(np.array_equal(trained[n], after[n]) for n in personal)  # set_scope: scope only
    b.save_personal(tmp_path / "personal")
    fresh = _backend(tiny_policies, synthetic_dataset, tmp_path, policy, scope)
    before = params_by_name(fresh, personal)
    assert any(not np.array_equal(before[n], trained[n]) for n in personal)
    assert fresh.load_personal(tmp_path / "personal") is True
    restored = params_by_name(fresh, personal)
    assert all(np.array_equal(restored[n], trained[n]) for n in personal)
    state_a = b.optimizer.state_dict()["state"]
    state_b = fresh.optimizer.state_dict()["state"]
    assert state_a.keys() == state_b.keys() and state_a
    k = next(iter(state_a))
    assert np.array_equal(state_a[k]["exp_avg"].numpy(), state_b[k]["exp_avg"].numpy())


def test_load_personal_without_state_is_false(tiny_policies, synthetic_dataset, tmp_path):
    b = _backend(tiny_policies, synthetic_dataset, tmp_path, "smolvla", "action_head")
    assert b.load_personal(tmp_path / "nothing-here") is False


def test_lora_scope_round_trip(tiny_policies, synthetic_dataset, tmp_path, policy):
    b = _backend(
        tiny_policies, synthetic_dataset, tmp_path, policy, "lora", lora={"r": 4, "alpha": 8}
    )
    names = [s.name for s in b.manifest().tensors]
    adapters = [n for n in names if ".lora_A." in n or ".lora_B." in n]
    assert adapters and len(adapters) % 2 == 0
    full_rank = [n for n in names if n not in adapters]
    if policy == "groot":  # the embodiment projector trains full-rank next to the adapters
        assert full_rank and all(n.startswith("_groot_model.action_head.") for n in names)
    else:
        assert not full_rank
    base = [n for n, p in b.policy.named_parameters() if "base_layer" in n]
    base_before = params_by_name(b, base)
    g = perturbed(b.get_scope(), seed=3)
    b.set_scope(g)
    assert all(np.array_equal(b.get_scope()[k], g[k]) for k in g)
    res = b.train(TrainPlan(round=0, local_steps=2))
    assert list(res.delta) == names
    assert any(np.any(res.delta[n] != 0) for n in adapters if ".lora_B." in n)
    base_after = params_by_name(b, base)
    assert all(np.array_equal(base_before[n], base_after[n]) for n in base)  # base frozen


def test_lora_adapters_start_equal_on_every_site(tiny_policies, synthetic_dataset, tmp_path):
    exp = make_exp(
        tiny_policies("smolvla"), synthetic_dataset, "smolvla", "lora", lora={"r": 4, "alpha": 8}
    )
    a = make_backend(exp, tmp_path / "a", site_id="site-0").get_scope()
    b = make_backend(exp, tmp_path / "b", site_id="site-1", episodes=[6, 7, 8]).get_scope()
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_outside_scope_frozen_freezes_the_rest(tiny_policies, synthetic_dataset, tmp_path):
    b = _backend(
        tiny_policies, synthetic_dataset, tmp_path, "smolvla", "action_head", outside_scope="frozen"
    )
    assert b.layout.personal == {}
    rest = [n for n, p in b.policy.named_parameters() if n not in b.layout.scope]
    assert rest and all(
        not p.requires_grad for n, p in b.policy.named_parameters() if n in set(rest)
    )
    before = params_by_name(b, rest[:5])
    b.train(TrainPlan(round=0, local_steps=2))
    after = params_by_name(b, rest[:5])
    assert all(np.array_equal(before[n], after[n]) for n in before)
