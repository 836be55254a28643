"""Recipes: every knob is the policy's published preset unless the YAML sets it.

The expected values are lerobot 0.6.1's own (SmolVLAConfig, PI05Config, GrootConfig and
TrainPipelineConfig.batch_size), written out here so that a lerobot upgrade that moves a
preset fails loudly instead of silently changing the paper's runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from dvla.client.backends.lerobot_recipe import resolve_recipe
from dvla.common.config import LerobotBackendConfig, load_config
from tests.lerobot.helpers import make_backend, make_exp

pytestmark = pytest.mark.lerobot
PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper"

TOTAL = 160 * 250  # the SmolVLA FedAvg run's optimizer steps
PRESETS = {
    "smolvla": dict(
        lr=1e-4, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-10, grad_clip_norm=10,
        warmup_steps=1000, decay_steps=30_000, decay_lr=2.5e-6,
    ),
    "pi05": dict(
        lr=2.5e-5, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.01, grad_clip_norm=1.0,
        warmup_steps=1000, decay_steps=30_000, decay_lr=2.5e-6,
    ),
    # GR00T: HF-Trainer cosine with 5% warmup of the whole run (warmup_ratio 0.05).
    "groot": dict(
        lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-5, grad_clip_norm=1.0,
        warmup_steps=math.ceil(TOTAL * 0.05),
    ),
}  # fmt: skip


def _policy_config(policy: str):  # type: ignore[no-untyped-def]
    import lerobot.policies.factory  # noqa: F401
    from lerobot.configs.policies import PreTrainedConfig

    return PreTrainedConfig.get_choice_class(policy)()


def _cfg(policy: str, **kw: object) -> LerobotBackendConfig:
    return LerobotBackendConfig.model_validate({"policy": policy, "pretrained": "x", **kw})


@pytest.mark.parametrize("policy", sorted(PRESETS))
def test_unset_knobs_are_the_policys_preset(policy: str) -> None:
    r = resolve_recipe(_cfg(policy), _policy_config(policy), TOTAL)
    knobs = r.knobs()
    assert knobs["batch_size"] == 8  # lerobot-train's default; no policy sets its own
    assert knobs["optimizer"] == "AdamWConfig"
    for k, v in PRESETS[policy].items():
        assert knobs[k] == v, k
    assert r.source == {}  # every value is the preset's
    assert "preset" in r.describe() and "yaml" not in r.describe()


def test_yaml_knobs_replace_the_preset_and_say_so() -> None:
    cfg = _cfg(
        "smolvla",
        batch_size=32,
        lr=5e-5,
        optimizer={"weight_decay": 0.0, "betas": [0.9, 0.99]},
        scheduler={"warmup_steps": 10},
    )
    r = resolve_recipe(cfg, _policy_config("smolvla"), TOTAL)
    k = r.knobs()
    assert (k["batch_size"], k["lr"], k["weight_decay"], k["betas"]) == (32, 5e-5, 0.0, (0.9, 0.99))
    assert (k["warmup_steps"], k["decay_steps"], k["decay_lr"]) == (10, 30_000, 2.5e-6)
    assert r.scheduler.peak_lr == 5e-5
    assert r.source == {
        "batch_size": "yaml",
        "lr": "yaml",
        "betas": "yaml",
        "weight_decay": "yaml",
        "warmup_steps": "yaml",
    }
    assert k["eps"] == 1e-8 and k["grad_clip_norm"] == 10  # untouched knobs stay preset


def test_a_knob_the_preset_lacks_is_refused() -> None:
    with pytest.raises(ValueError, match=r"decay_steps.*DiffuserSchedulerConfig.*warmup_steps"):
        resolve_recipe(_cfg("groot", scheduler={"decay_steps": 5}), _policy_config("groot"), 100)


def test_the_site_trains_with_the_resolved_recipe(tiny_policies, synthetic_dataset, tmp_path):  # type: ignore[no-untyped-def]
    exp = make_exp(tiny_policies("smolvla"), synthetic_dataset, "smolvla", batch_size=None)
    b = make_backend(exp, tmp_path / "state")
    assert b.batch_size == 8 and b.recipe.source == {"lr": "yaml"}  # helpers set lr
    assert b.optimizer.defaults["weight_decay"] == b.pcfg.optimizer_weight_decay
    assert b.grad_clip_norm == b.pcfg.optimizer_grad_clip_norm


def test_the_dry_run_prints_the_recipe() -> None:
    from dvla.experiment.plan import format_plan, make_plan

    text = format_plan(
        make_plan(load_config(PAPER / "pi05_libero_fedavg.yaml"), dataset_optional=True)
    )
    assert "recipe" in text
    assert "batch_size      8" in text and "weight_decay    0.01" in text
    # What lerobot-train's Accelerator and the policy config make of it (pi0.5: dtype).
    assert "mixed_precision no" in text and "grad_checkpoint off" in text


@pytest.mark.parametrize(
    ("policy", "fields", "device", "expected"),
    [
        ("pi05", {"dtype": "bfloat16"}, "cpu", "bf16"),
        ("pi05", {"dtype": "float32"}, "cuda", "no"),
        ("smolvla", {"use_amp": False}, "cuda", None),
        ("smolvla", {"use_amp": True}, "cpu", "bf16"),  # torch's CPU autocast dtype
        ("smolvla", {"use_amp": True}, "cuda", "fp16"),  # and CUDA's
    ],
)
def test_mixed_precision_is_lerobot_trains(policy, fields, device, expected) -> None:  # type: ignore[no-untyped-def]
    from dvla.client.backends.lerobot_recipe import lerobot_mixed_precision

    pcfg = _policy_config(policy)
    for k, v in fields.items():
        object.__setattr__(pcfg, k, v)
    assert lerobot_mixed_precision(pcfg, device) == expected


def test_the_sites_step_is_lerobots_update_policy(
    tiny_policies, synthetic_dataset, tmp_path, monkeypatch
) -> None:  # type: ignore[no-untyped-def]
    """Every local step goes through lerobot-train's update_policy, with the site's
    optimizer, clip norm and prepared policy; its loss is the one the site reports."""
    from lerobot.scripts import lerobot_train

    from dvla.client.backend import TrainPlan

    calls = []
    real = lerobot_train.update_policy

    def spy(tracker, policy, batch, optimizer, grad_clip_norm, **kw):  # type: ignore[no-untyped-def]
        out = real(tracker, policy, batch, optimizer, grad_clip_norm, **kw)
        calls.append((policy, optimizer, grad_clip_norm, kw["accelerator"], out[0].loss.val))
        return out

    monkeypatch.setattr(lerobot_train, "update_policy", spy)
    exp = make_exp(tiny_policies("smolvla"), synthetic_dataset, "smolvla")
    b = make_backend(exp, tmp_path / "state")
    b.train(TrainPlan(round=0, local_steps=3))
    assert len(calls) == 3
    assert all(c[0] is b._model and c[1] is b.optimizer and c[3] is b.accelerator for c in calls)
    assert {c[2] for c in calls} == {b.grad_clip_norm}
    assert [c[4] for c in calls] == b.last_losses
