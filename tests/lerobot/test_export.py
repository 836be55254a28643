"""Export: a federated scope becomes a directory that lerobot's own loaders read."""

from __future__ import annotations

import numpy as np
import pytest

from dvla.client.backend import TrainPlan
from tests.lerobot.helpers import make_backend, make_exp

pytestmark = pytest.mark.lerobot


def _predict(policy_dir, dataset, policy_name: str):
    """Load with lerobot alone (tiny pi0.5 needs its size context) and predict one action."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from dvla.client.backends.lerobot_sidecar import build_context

    cfg = PreTrainedConfig.from_pretrained(policy_dir)
    assert cfg.type == policy_name
    with build_context(policy_dir):
        policy = get_policy_class(cfg.type).from_pretrained(policy_dir)
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(policy_dir))
    frame = LeRobotDataset("local/ds", root=dataset, episodes=[0])[0]
    batch = {k: v for k, v in frame.items() if k.startswith("observation.")}
    batch["task"] = frame["task"]
    torch.manual_seed(0)
    with torch.no_grad():
        action = post(policy.select_action(pre(batch)))
    return policy, action


@pytest.mark.parametrize(
    "policy,scope",
    [
        ("smolvla", "full"),
        ("smolvla", "lora"),
        ("smolvla", "action_head"),
        ("pi05", "full"),
        ("groot", "full"),
    ],
)
def test_export_loads_with_lerobot_and_predicts(
    tiny_policies, synthetic_dataset, tmp_path, policy, scope
):
    from dvla.client.export import export_pretrained

    lora = {"r": 4, "alpha": 8} if scope == "lora" else None
    exp = make_exp(tiny_policies(policy), synthetic_dataset, policy, scope, lora=lora)
    b = make_backend(exp, tmp_path / "state")
    scope_values = b.get_scope()
    delta = b.train(TrainPlan(round=0, local_steps=2)).delta
    scope_values = {k: scope_values[k] + delta[k] for k in scope_values}
    personal_dir = None
    if b.layout.personal:
        personal_dir = tmp_path / "personal"
        b.save_personal(personal_dir)
    out = export_pretrained(exp, scope_values, tmp_path / "export", personal_dir)
    loaded, action = _predict(out, synthetic_dataset, policy)
    assert tuple(action.shape) == (1, 7) and bool(np.isfinite(action.numpy()).all())
    weights = dict(loaded.named_parameters())
    if scope == "lora":  # merged: the base weight moved by scale * B @ A, no peft left
        assert not any("lora_" in n or "base_layer" in n for n in weights)
        trained = {n: p.detach().numpy() for n, p in b.policy.named_parameters()}
        name = next(n for n in trained if n.endswith(".base_layer.weight"))
        stem = name.removesuffix(".base_layer.weight")
        lora_a = scope_values[f"{stem}.lora_A.default.weight"]
        lora_b = scope_values[f"{stem}.lora_B.default.weight"]
        expected = trained[name] + (8 / 4) * lora_b @ lora_a
        merged = weights[f"{stem}.weight"].detach().numpy()
        np.testing.assert_allclose(merged, expected, rtol=1e-5, atol=1e-6)
        assert not np.array_equal(merged, trained[name])
    else:
        for name, value in scope_values.items():
            np.testing.assert_array_equal(weights[name].detach().float().numpy(), value)
        for name, param in b.layout.personal.items():
            np.testing.assert_array_equal(weights[name].detach().numpy(), param.detach().numpy())
