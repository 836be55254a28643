"""Which tensors of a lerobot policy are federated (the scope) and which stay at the site.

A scope is a set of *trainable* parameters named as in the policy's state dict, in
state-dict order, tied tensors once (``named_parameters`` keeps the first name of a
shared tensor: GR00T's ``lm_head`` is ``embed_tokens``). The trainable parameters outside
the scope are the site's personal part (partial federation, paper Table III). Frozen
parameters are neither: they keep their pretrained values everywhere.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from dvla.client.backends.lerobot_policies import PolicySpec
from dvla.common.config import LoraConfig
from dvla.common.tensors import Manifest, TensorSpec

_DTYPE_NAMES = {
    "torch.float32": "float32",
    "torch.bfloat16": "bfloat16",
    "torch.float16": "float16",
}
_LORA_MARKERS = (".lora_A.", ".lora_B.")


@dataclass
class ScopeLayout:
    """The scope's and the personal part's parameters, by name, in state-dict order."""

    scope: dict[str, Any]  # name -> torch.nn.Parameter
    personal: dict[str, Any]
    manifest: Manifest

    @property
    def trainable(self) -> list[Any]:
        return [*self.scope.values(), *self.personal.values()]


def dtype_name(dtype: Any) -> str:
    name = _DTYPE_NAMES.get(str(dtype))
    if name is None:
        raise ValueError(
            f"parameter dtype {dtype} cannot be federated; valid: "
            f"{', '.join(_DTYPE_NAMES.values())}"
        )
    return name


def _matches(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name.startswith(p) for p in prefixes)


def freeze_unused(module, spec: PolicySpec) -> None:
    """Freeze what no loss reaches (e.g. pi0.5's LM heads): no optimizer state, no deltas."""
    for name, param in module.named_parameters():
        if _matches(name, spec.unused):
            param.requires_grad_(False)


def lora_target_regex(spec: PolicySpec, targets: list[str] | None) -> str:
    """A peft ``target_modules`` regex: the target names, within the spec's prefix."""
    names = targets if targets else list(spec.lora_targets)
    alternatives = "|".join(re.escape(t) for t in names)
    within = re.escape(spec.lora_within) if spec.lora_within else ""
    return rf"^{within}(.*\.)?({alternatives})$"


def inject_lora(module, spec: PolicySpec, lora: LoraConfig, *, seed: int) -> int:
    """Add peft LoRA adapters in place (module names stay the policy's own).

    The adapters' random init is seeded by the experiment only, so every site starts from
    the same adapters (the initial global). Afterwards only the adapters (and the spec's
    full-rank modules) are trainable. Returns the number of adapted modules.
    """
    import torch
    from peft import LoraConfig as PeftLoraConfig
    from peft import inject_adapter_in_model

    peft_cfg = PeftLoraConfig(
        r=lora.r,
        lora_alpha=lora.alpha,
        lora_dropout=lora.dropout,
        target_modules=lora_target_regex(spec, lora.target_modules),
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        inject_adapter_in_model(peft_cfg, module)
    adapted = 0
    for name, param in module.named_parameters():
        is_adapter = any(m in name for m in _LORA_MARKERS)
        adapted += is_adapter and ".lora_A." in name
        param.requires_grad_(is_adapter or _matches(name, spec.lora_full_rank))
    if adapted == 0:
        raise ValueError(
            f"LoRA target_modules {lora.target_modules or list(spec.lora_targets)} "
            f"matched no module of the {spec.name} policy; give names of its "
            "nn.Linear modules (e.g. q_proj, v_proj)"
        )
    return adapted


def merge_lora(module) -> None:
    """Fold every LoRA adapter into its base weight and remove the peft wrappers."""
    from peft.tuners.lora import LoraLayer

    wrappers = [(name, m) for name, m in module.named_modules() if isinstance(m, LoraLayer)]
    for name, wrapper in wrappers:
        wrapper.merge(safe_merge=True)
        parent_name, _, child = name.rpartition(".")
        parent = module.get_submodule(parent_name) if parent_name else module
        setattr(parent, child, wrapper.get_base_layer())


def resolve_scope(
    module, spec: PolicySpec, scope: str, outside_scope: str = "personal"
) -> ScopeLayout:
    """Split the trainable parameters into the federated scope and the personal part.

    With ``outside_scope="frozen"`` the trainable parameters outside the scope are frozen
    instead of kept personal (e.g. GR00T's action-head-only recipe, paper Table I).
    """
    prefixes = {"action_head": spec.action_head, "backbone": spec.backbone}.get(scope)
    scope_params: dict[str, Any] = {}
    personal: dict[str, Any] = {}
    for name, param in module.named_parameters():  # tied tensors once, first name
        if not param.requires_grad:
            continue
        in_scope = prefixes is None or _matches(name, prefixes)
        if not in_scope and outside_scope == "frozen":
            param.requires_grad_(False)
            continue
        (scope_params if in_scope else personal)[name] = param
    if not scope_params:
        raise ValueError(
            f"scope {scope!r} of the {spec.name} policy holds no trainable "
            "parameter; check the policy's module names and backend.scope"
        )
    manifest = Manifest.of(
        TensorSpec(n, tuple(p.shape), dtype_name(p.dtype)) for n, p in scope_params.items()
    )
    return ScopeLayout(scope=scope_params, personal=personal, manifest=manifest)
