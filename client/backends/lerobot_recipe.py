"""A site's training recipe: the policy's published preset, with the YAML's overrides.

The paper trains "with AdamW at each policy's published fine-tuning hyperparameters"
(Sec. IV-B): the optimizer and scheduler presets of the policy's lerobot config
(``get_optimizer_preset`` / ``get_scheduler_preset``, read from the checkpoint's
config.json) and lerobot's training batch size (``TrainPipelineConfig.batch_size``; no
policy config of lerobot 0.6.1 carries its own, GR00T's ``batch_size`` field is a
deprecated, unused one). Every knob the YAML sets replaces the preset's value; the
resolved recipe records where each value came from, so a plan can print it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from dvla.common.config import LerobotBackendConfig

PRESET = "preset"
YAML = "yaml"


def lerobot_batch_size() -> int:
    """lerobot-train's default batch size (what `lerobot-train --policy.path=...` uses)."""
    from lerobot.configs.train import TrainPipelineConfig

    default: Any = next(
        f.default for f in dataclasses.fields(TrainPipelineConfig) if f.name == "batch_size"
    )
    return int(default)


def lerobot_mixed_precision(pcfg: Any, device: str) -> str | None:
    """accelerate's ``mixed_precision`` for ``pcfg`` on ``device``, derived as lerobot-train
    derives it (``lerobot_train.train``, 0.6.1): from the policy's ``dtype`` where it has
    one (pi0.5), else its ``use_amp`` at torch's autocast dtype for the device; None leaves
    accelerate's default (full precision)."""
    import torch

    mapping = {"bfloat16": "bf16", "float16": "fp16", "float32": "no"}
    if hasattr(pcfg, "dtype"):
        return mapping.get(getattr(pcfg, "dtype", None))  # type: ignore[arg-type]
    if getattr(pcfg, "use_amp", False):
        autocast = torch.get_autocast_dtype(torch.device(device).type)
        return {torch.bfloat16: "bf16", torch.float16: "fp16"}[autocast]
    return None


def precision_text(pcfg: Any, device: str) -> str:
    """The mixed precision a site on ``device`` ("auto": each kind) trains at."""
    devices = ("cuda", "cpu") if device == "auto" else (device,)
    values = {d: lerobot_mixed_precision(pcfg, d) or "no" for d in devices}
    text = (
        next(iter(values.values()))
        if len(set(values.values())) == 1
        else ", ".join(f"{v} on {d}" for d, v in values.items())
    )
    if getattr(pcfg, "type", None) == "groot" and getattr(pcfg, "use_bf16", False):
        text += " (GR00T's forward autocasts itself to bf16 on CUDA: use_bf16)"
    return text


def checkpointing_text(pcfg: Any) -> str:
    """Whether the policy recomputes activations in backward (its own config knob)."""
    for knob in ("gradient_checkpointing", "enable_gradient_checkpointing"):
        if hasattr(pcfg, knob):
            return "on" if getattr(pcfg, knob) else "off"
    return f"off (no such knob in {type(pcfg).__name__})"


@dataclass
class Recipe:
    """The resolved knobs; ``source`` maps each knob to "preset" or "yaml"."""

    batch_size: int
    optimizer: Any  # lerobot AdamWConfig
    scheduler: Any  # lerobot LRSchedulerConfig or None
    source: dict[str, str] = field(default_factory=dict)
    # What lerobot-train's Accelerator and the policy's config make of the recipe.
    mixed_precision: str = "no"
    gradient_checkpointing: str = "off"

    @property
    def grad_clip_norm(self) -> float:
        return float(self.optimizer.grad_clip_norm)

    def knobs(self) -> dict[str, Any]:
        """Name -> value of every knob, in a stable order."""
        o = self.optimizer
        out: dict[str, Any] = {
            "batch_size": self.batch_size,
            "optimizer": type(o).__name__,
            "lr": o.lr,
            "betas": tuple(o.betas),
            "eps": o.eps,
            "weight_decay": o.weight_decay,
            "grad_clip_norm": o.grad_clip_norm,
        }
        s = self.scheduler
        if s is not None:
            out["scheduler"] = type(s).__name__
            out["warmup_steps"] = s.num_warmup_steps
            if hasattr(s, "num_decay_steps"):
                out["decay_steps"] = s.num_decay_steps
                out["decay_lr"] = s.decay_lr
        out["mixed_precision"] = self.mixed_precision
        out["grad_checkpoint"] = self.gradient_checkpointing
        return out

    def describe(self) -> str:
        """One line per knob: value and origin (for `decent-vla run --dry-run`)."""
        lines = []
        for k, v in self.knobs().items():
            origin = self.source.get(k, PRESET)
            lines.append(f"  {k:<15} {v!s:<40} {origin}")
        return "\n".join(lines)


def resolve_recipe(
    cfg: LerobotBackendConfig, pcfg: Any, total_steps: int, device: str | None = None
) -> Recipe:
    """The preset of policy config ``pcfg``, overridden by what ``cfg`` sets.

    ``total_steps`` is the site's whole run (rounds x local steps): GR00T's warmup is a
    ratio of its ``max_steps``, which the federation sets to that.
    """
    if hasattr(pcfg, "max_steps"):
        pcfg.max_steps = total_steps
    opt = pcfg.get_optimizer_preset()
    sched = pcfg.get_scheduler_preset()
    source: dict[str, str] = {}

    def put(obj: Any, attr: str, value: Any, knob: str) -> None:
        if value is not None and obj is not None and hasattr(obj, attr):
            setattr(obj, attr, value)
            source[knob] = YAML

    o = cfg.optimizer
    put(opt, "lr", cfg.lr, "lr")
    put(opt, "betas", o.betas, "betas")
    put(opt, "eps", o.eps, "eps")
    put(opt, "weight_decay", o.weight_decay, "weight_decay")
    put(opt, "grad_clip_norm", o.grad_clip_norm, "grad_clip_norm")
    _override_scheduler(cfg, sched, put)
    batch = cfg.batch_size if cfg.batch_size is not None else lerobot_batch_size()
    if cfg.batch_size is not None:
        source["batch_size"] = YAML
    precision = precision_text(pcfg, device or cfg.device)
    return Recipe(batch, opt, sched, source, precision, checkpointing_text(pcfg))


def _override_scheduler(cfg: LerobotBackendConfig, sched: Any, put: Any) -> None:
    if sched is None:
        return
    s = cfg.scheduler
    if cfg.lr is not None and hasattr(sched, "peak_lr"):
        sched.peak_lr = cfg.lr
        # The schedule decays towards decay_lr: never above a lower peak set here.
        if s.decay_lr is None:
            sched.decay_lr = min(sched.decay_lr, cfg.lr)
    put(sched, "num_warmup_steps", s.warmup_steps, "warmup_steps")
    put(sched, "num_decay_steps", s.decay_steps, "decay_steps")
    put(sched, "decay_lr", s.decay_lr, "decay_lr")
    unused = [
        k
        for k, attr in (("decay_steps", "num_decay_steps"), ("decay_lr", "decay_lr"))
        if getattr(s, k) is not None and not hasattr(sched, attr)
    ]
    if unused:
        raise ValueError(
            f"backend.scheduler sets {', '.join(unused)}, which {type(sched).__name__} "
            f"(the {cfg.policy} preset) does not have; valid here: warmup_steps"
        )


def preset_policy_config(cfg: LerobotBackendConfig) -> tuple[Any, str]:
    """The policy config whose presets a site will use, without building the policy.

    A local pretrained directory is read as is; a hub id that is not readable here
    (offline) falls back to the policy class's own defaults, with a note saying so.
    """
    import lerobot.policies.factory  # noqa: F401  (registers the policy config classes)
    from lerobot.configs.policies import PreTrainedConfig

    try:
        return PreTrainedConfig.from_pretrained(cfg.pretrained), f"from {cfg.pretrained}"
    except Exception:
        pcls = PreTrainedConfig.get_choice_class(cfg.policy)
        return pcls(), (
            f"{cfg.pretrained} unreadable here: {pcls.__name__} defaults shown "
            "(the checkpoint's config.json may set other values)"
        )


def plan_recipe(cfg: LerobotBackendConfig, total_steps: int) -> tuple[Recipe, str]:
    pcfg, note = preset_policy_config(cfg)
    return resolve_recipe(cfg, pcfg, max(1, total_steps)), note


def steps_note(total_steps: int, recipe: Recipe) -> str:
    """Why a cosine preset's decay is shorter here: lerobot fits it into the run."""
    s = recipe.scheduler
    decay = getattr(s, "num_decay_steps", None)
    if decay is None or total_steps >= decay:
        return ""
    scale = total_steps / decay
    return (
        f"lerobot scales a {decay}-step decay to the run's {total_steps} steps "
        f"(warmup {s.num_warmup_steps} -> {math.floor(s.num_warmup_steps * scale)})"
    )
