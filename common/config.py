"""The experiment schema: one YAML file is one experiment (paper Fig. 3).

Strict pydantic models (``extra="forbid"``): an unknown key or a wrong type fails with the
field's path and the valid choices. The policy backend, the aggregation strategy, the
delta codec and the runtime are plugins (common/plugins.py): ``experiment_model``
assembles the schema from the ones installed, with discriminated unions on ``name`` for
the backend and the strategy, so a new one edits nothing here. The paper's shorter
spelling (its Fig. 3 file) is normalised by config_aliases.py (docs/reference/aliases.md). No
torch and no lerobot here.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union, get_args

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    SerializeAsAny,
    ValidationError,
    create_model,
    model_validator,
)

from dvla.common.config_aliases import base_checkpoint, normalize_backend, normalize_experiment
from dvla.common.link_sizing import chunk_size_for

if TYPE_CHECKING:
    from dvla.common.plugins import Registry

MiB = 1024 * 1024
# gRPC's default receive limit is 4 MiB; chunks stay well below the 8 MiB message bound
# of the wire contract even when zstd expands an incompressible frame slightly.
MAX_CHUNK_SIZE_BYTES = 6 * MiB


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PluginConfig(_Strict):
    """The base of a plugin's section (``backend``, ``fl.strategy``): each plugin's model
    narrows ``name`` to its YAML spelling, ``name: Literal["krum"] = "krum"``."""

    name: str


# ---------------------------------------------------------------------------- backends
class LoraConfig(_Strict):
    """LoRA adapters through peft (paper default: r=64, alpha=128 on attention and MLP)."""

    # Rank of each adapter pair (peft's r).
    r: int = Field(64, ge=1, le=4096)
    # The adapters' update is scaled by alpha / r (peft's lora_alpha).
    alpha: float = Field(128.0, gt=0)
    # Dropout on the adapters' input while training (peft's lora_dropout).
    dropout: float = Field(0.0, ge=0.0, lt=1.0)
    # None: the policy's default attention and MLP projections.
    target_modules: list[str] | None = None


class OptimizerConfig(_Strict):
    """Overrides of the policy's published AdamW preset (``get_optimizer_preset``); each
    knob left unset (None) keeps the preset's value. The learning rate is ``backend.lr``."""

    betas: tuple[float, float] | None = None
    eps: float | None = Field(None, gt=0)
    weight_decay: float | None = Field(None, ge=0)
    # 0 turns clipping off.
    grad_clip_norm: float | None = Field(None, ge=0)


class SchedulerConfig(_Strict):
    """Overrides of the policy's LR scheduler preset (``get_scheduler_preset``); unset
    knobs keep the preset. SmolVLA and pi0.5 use cosine decay with warmup (all three
    knobs); GR00T a cosine schedule with warmup only (warmup_steps)."""

    warmup_steps: int | None = Field(None, ge=0)
    decay_steps: int | None = Field(None, ge=1)
    decay_lr: float | None = Field(None, ge=0)


class LerobotBackendConfig(PluginConfig):
    """A real lerobot VLA policy at each site."""

    name: Literal["lerobot"] = "lerobot"
    # A lerobot policy plugin (common/plugins.py LerobotPolicyPlugin); experiment_model
    # narrows it to the installed names. Left out: SmolVLA, the paper's Fig. 3 policy.
    policy: str = "smolvla"
    # Hub repo id (e.g. lerobot/smolvla_base) or a local pretrained directory. Left out:
    # the policy's base checkpoint (its plugin's base_checkpoint), and on LIBERO its
    # rename_map and empty_cameras too.
    pretrained: str = Field(default_factory=base_checkpoint)
    # Left out with lora set: lora.
    scope: Literal["full", "action_head", "backbone", "lora"] = "full"
    # What happens to the parameters outside the scope. "frozen": only the scope trains
    # (GR00T's published recipe trains its DiT action head alone, paper Table I).
    # "personal": everything trains and the remainder stays at the site, never uploaded
    # (the personalization runs of paper Table III).
    outside_scope: Literal["frozen", "personal"] = "frozen"
    lora: LoraConfig | None = None
    # Where each site trains: auto takes CUDA when torch sees a device, else the CPU.
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # The recipe: each knob left unset (None) is the policy's published preset, resolved
    # at the site and printed by `decent-vla run --dry-run` (client/backends/
    # lerobot_recipe.py). Batch size per optimizer step (None: lerobot's training default,
    # TrainPipelineConfig.batch_size; no policy config of lerobot 0.6.1 sets its own).
    batch_size: int | None = Field(None, ge=1)
    # DataLoader worker processes per site (0: batches load in the training process).
    num_workers: int = Field(0, ge=0)
    # Peak learning rate of the optimizer and of the scheduler (None: the preset's).
    lr: float | None = Field(None, gt=0)
    optimizer: OptimizerConfig = OptimizerConfig()
    scheduler: SchedulerConfig = SchedulerConfig()
    # Torch intra-op threads per site process (1 keeps shared cores stable).
    torch_threads: int = Field(1, ge=1)
    # Seeds each site's batches and noise draws, mixed with the site id and the round.
    seed: int = 0
    # Dataset (and LIBERO env) observation key -> the key the checkpoint reads, applied by
    # lerobot's RenameObservationsProcessorStep in training, validation, evaluation and
    # the exported pre-processor (lerobot's --rename_map), e.g. lerobot/smolvla_base:
    # {observation.images.image: observation.images.camera1, ...}.
    rename_map: dict[str, str] = Field(default_factory=dict)
    # Extra camera views the policy pads with a masked blank image (lerobot's
    # --policy.empty_cameras; SmolVLA and pi0.5) when the data has fewer views than the
    # checkpoint was pretrained with.
    empty_cameras: int = Field(0, ge=0, le=8)

    @model_validator(mode="before")
    @classmethod
    def _aliases(cls, data: Any) -> Any:
        return normalize_backend(data)

    @model_validator(mode="after")
    def _lora_needs_scope(self) -> LerobotBackendConfig:
        if self.lora is not None and self.scope != "lora":
            raise ValueError(
                f"backend.lora is set but backend.scope is {self.scope!r}; the adapters "
                "are federated with scope: lora (or leave scope out: lora implies it); "
                f"to federate scope {self.scope!r}, drop lora"
            )
        if self.outside_scope == "personal" and self.scope == "full":
            raise ValueError(
                "backend.outside_scope is 'personal' but backend.scope is 'full', "
                "which leaves nothing outside the scope; use scope action_head "
                "or backbone, or outside_scope: frozen"
            )
        return self._policy_checks()

    def _policy_checks(self) -> LerobotBackendConfig:
        from dvla.common.plugins import lerobot_policy

        spec = lerobot_policy(self.policy)
        if spec is None:  # only the base model takes any name; spec_for refuses it
            return self
        try:
            spec.check_scope(self.scope)
        except ValueError as err:
            raise ValueError(f"backend.scope: {err}") from None
        if not self.pretrained and "pretrained" not in self.model_fields_set:
            raise ValueError(
                f"backend.pretrained is required: the {self.policy} policy names no base "
                "checkpoint (give a hub repo id or a local pretrained directory, e.g. one "
                f"`decent-vla make-tiny {self.policy}` writes)"
            )
        return self


class NumpyBackendConfig(PluginConfig):
    """A small deterministic numpy 'policy' for protocol tests and transport benchmarks.

    Not a robot policy: each local step moves the parameters towards a per-site target.
    """

    name: Literal["numpy"] = "numpy"
    # Tensor shapes of the scope; names are t000, t001, ...
    shapes: list[list[int]] = Field(default_factory=lambda: [[64, 32], [32], [7, 64]])
    # Step size of each local gradient step.
    lr: float = Field(0.1, gt=0)
    # Seeds the initial scope (every site's) and each site's target.
    seed: int = 0
    # Seconds of simulated compute per local step (0 for protocol tests).
    step_time_s: float = Field(0.0, ge=0)


# ---------------------------------------------------------------------------- data
# A site id, as the server checks it (server/sites.py): 1-64 characters.
SiteId = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]


class PartitionConfig(_Strict):
    # site_owned: no split; every site brings its own dataset (the real multi-lab case)
    # and declares its shard, checked against data.features.
    scheme: Literal["task_round_robin", "iid", "dirichlet", "explicit", "site_owned"] = (
        "task_round_robin"
    )
    # Sites of the federation: the partition makes one shard per site.
    num_clients: int = Field(1, ge=1, le=1024)
    # Seeds the split (iid, dirichlet) and the sites sampled each round (fl.fraction_fit).
    seed: int = 0
    # dirichlet: concentration over tasks.
    alpha: float | None = Field(None, gt=0)
    # explicit: task indices per client, one list per client.
    clients: list[list[int]] | None = None
    # Fraction of each client's episodes held out for the offline validation metric.
    val_fraction: float = Field(0.0, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _scheme_params(self) -> PartitionConfig:
        if self.scheme == "dirichlet" and self.alpha is None:
            raise ValueError("partitioning.alpha is required for scheme 'dirichlet'")
        if self.scheme == "explicit":
            if not self.clients:
                raise ValueError(
                    "partitioning.clients (task lists per client) is required for scheme 'explicit'"
                )
            if len(self.clients) != self.num_clients:
                raise ValueError(
                    f"partitioning.clients lists {len(self.clients)} clients "
                    f"but num_clients is {self.num_clients}"
                )
        return self


class DataConfig(_Strict):
    # Hub repo id or a local LeRobotDataset directory; None for the numpy backend.
    repo_id: str | None = None
    # Local root of the dataset (lerobot's `root`), when it is not in the HF cache.
    root: str | None = None
    partitioning: PartitionConfig = PartitionConfig()
    # What a site's FedAvg weight n_k is: its training shard's frames (default) or episodes.
    weighting: Literal["frames", "episodes"] = "frames"
    # Feature name -> shape every site's dataset must have (e.g. observation.state: [8]).
    # Required by scheme site_owned, where each site brings its own data: the experiment
    # states the features, never the first site to register.
    features: dict[str, list[int]] | None = None
    # scheme site_owned: the dataset each site trains on, by site id (a hub id or a path
    # on that site's machine), for the sites `decent-vla run` starts; a remote site names
    # its own with dvla-client --data. A site left out trains on data.repo_id.
    site_sources: dict[SiteId, str] | None = Field(None, exclude_if=lambda v: v is None)
    # The normalizer (lerobot's mean/std, min/max or quantile statistics of state and
    # action) the sites train with and the export carries (docs/explanation/
    # feature-statistics.md). pooled: one for the global policy. With a split dataset it
    # is the dataset's own statistics, which every site reads; with site_owned the server
    # pools the statistics each site computes of its own data (exact moments, quantiles
    # from mergeable sketches) once round 1 opens, and sends them in every round's plan.
    # per_site: each site normalizes with the statistics of its own training shard, which
    # stay with it like the personal remainder (each site's personalized export carries
    # its own). Left out of the dump at pooled: existing experiments keep their hashes.
    normalization: Literal["pooled", "per_site"] = Field(
        "pooled", exclude_if=lambda v: v == "pooled"
    )

    @model_validator(mode="after")
    def _site_owned_features(self) -> DataConfig:
        if self.partitioning.scheme == "site_owned" and not self.features:
            raise ValueError(
                "data.features (feature name -> shape, e.g. {observation.state: [8], "
                "action: [7]}) is required for partitioning scheme 'site_owned': every "
                "site brings its own dataset and is checked against these"
            )
        if self.site_sources is not None and self.partitioning.scheme != "site_owned":
            raise ValueError(
                "data.site_sources names a dataset per site, which only scheme site_owned "
                f"uses (the scheme is {self.partitioning.scheme!r}, which splits "
                "data.repo_id): use scheme site_owned or leave data.site_sources out"
            )
        return self

    def source_of(self, site_id: str) -> str | None:
        """The dataset ``site_id`` trains on when the launcher starts it."""
        return (self.site_sources or {}).get(site_id, self.repo_id)

    @property
    def any_source(self) -> str | None:
        """A dataset whose features a dry run or a pin may read: data.repo_id, else the
        first site's own (site_owned)."""
        if self.repo_id is not None or not self.site_sources:
            return self.repo_id
        return next(iter(self.site_sources.values()))


# ---------------------------------------------------------------------------- strategies
class FedAvgConfig(PluginConfig):
    name: Literal["fedavg"] = "fedavg"
    # Server learning rate applied to the mean delta (1.0 is plain FedAvg).
    server_lr: float = Field(1.0, gt=0)


class FedAvgMConfig(PluginConfig):
    name: Literal["fedavgm"] = "fedavgm"
    server_lr: float = Field(1.0, gt=0)
    momentum: float = Field(0.9, ge=0, lt=1)


class FedProxConfig(PluginConfig):
    """FedAvg on the server; mu/2 ||theta - theta_global||^2 in each site's local loss."""

    name: Literal["fedprox"] = "fedprox"
    mu: float = Field(0.01, gt=0)  # paper Sec. IV-C


class _FedOptConfig(PluginConfig):
    # Reddi et al. 2021, "Adaptive Federated Optimization".
    lr: float = Field(1e-3, gt=0)  # paper: FedAdam with server lr 1e-3
    beta1: float = Field(0.9, ge=0, lt=1)
    beta2: float = Field(0.99, ge=0, lt=1)
    tau: float = Field(1e-9, gt=0)


class FedAdamConfig(_FedOptConfig):
    name: Literal["fedadam"] = "fedadam"
    # false: Reddi et al.'s Algorithm 2 as written, no bias correction (what the paper's
    # lr 1e-3 ran with). true: Flower's FedAdam (flwr.server.strategy): step t is scaled by
    # sqrt(1 - beta2^(t+1)) / (1 - beta1^(t+1)), Adam's correction with exponent t + 1;
    # at beta1 0.9, beta2 0.99 that is 0.74, 0.64, 0.58, 0.54 in rounds 1-4, 0.47 in round
    # 12, 0.80 in round 100. Left out of the dump when false: existing experiments keep
    # their hash.
    bias_correction: bool = Field(False, exclude_if=lambda v: not v)


class FedYogiConfig(_FedOptConfig):
    name: Literal["fedyogi"] = "fedyogi"


class FedAdagradConfig(_FedOptConfig):
    name: Literal["fedadagrad"] = "fedadagrad"


class MedianConfig(PluginConfig):
    """Coordinate-wise median of the site deltas (robust to a minority of bad sites)."""

    name: Literal["median"] = "median"
    server_lr: float = Field(1.0, gt=0)


class TrimmedMeanConfig(PluginConfig):
    """Coordinate-wise mean after dropping the beta fraction at each end."""

    name: Literal["trimmed_mean"] = "trimmed_mean"
    server_lr: float = Field(1.0, gt=0)
    beta: float = Field(0.1, ge=0, lt=0.5)


def fraction_of(fraction: float, count: int) -> int:
    """``fraction`` of ``count`` sites, rounded up (0.5 of 3 is 2): fl.fraction_fit's
    draw (server/sampling.py) and fl.min_sites' default."""
    # round(): 0.3 x 10 is 3.0000000000000004 in floats, which must not make 4.
    return math.ceil(round(fraction * count, 9))


def _runtime_modes(execution: object) -> tuple[str, ...] | None:
    """The modes of the runtime ``execution`` names (None: no such runtime installed)."""
    from dvla.common.plugins import registry

    found = registry().find("runtime", execution)
    return None if found is None else tuple(found.spec.modes)


def _default_mode(execution: object) -> Any:
    """fl.runtime_mode left out: the runtime's first mode (None for one that takes none)."""
    return (_runtime_modes(execution) or (None,))[0]


def _runtime_mode_rule() -> str:
    """Which runtimes take which fl.runtime_mode, from the installed ones."""
    from dvla.common.plugins import registry

    groups: dict[tuple[str, ...], list[str]] = {}
    for p in registry().of("runtime"):
        groups.setdefault(p.spec.modes, []).append(p.name)
    parts = []
    for modes, names in sorted(groups.items(), key=lambda g: not g[0]):
        verb = "takes" if len(names) == 1 else "take"
        takes = (
            f"{modes[0]} (the default)" + "".join(f" or {m}" for m in modes[1:])
            if modes
            else "none (leave it out)"
        )
        parts.append(f"{' and '.join(names)} {verb} {takes}")
    return "; ".join(parts)


# fl.max_update_norm_ratio's default (left out of the canonical dump at this value, so
# the hashes of experiments written before it existed stay).
MAX_UPDATE_NORM_RATIO = 100.0


class FLConfig(_Strict):
    # Who runs the rounds, a runtime plugin (common/plugins.py): decent-vla's own server
    # and sites, on this machine (local) or remote (grpc), or Flower or NVIDIA FLARE
    # (optional extras). experiment_model narrows it to the installed names.
    execution: str = "local"
    # Flower and NVFlare run one app two ways, chosen at launch. simulation: every site on
    # this machine (Flower's simulation runtime, NVFlare's simulator), both frameworks'
    # default and ours. deployment: the job goes to a running federation whose sites run
    # elsewhere (a Flower SuperLink, an NVFlare POC or production system). None with local
    # and grpc, which say it themselves, and then left out of the dump: their hashes stay.
    runtime_mode: Literal["simulation", "deployment"] | None = Field(
        default_factory=lambda seen: _default_mode(seen.get("execution")),
        exclude_if=lambda v: v is None,
    )
    # experiment_model narrows it to the union of the installed strategies' models.
    strategy: SerializeAsAny[PluginConfig] = FedAvgConfig()
    # Rounds of the federation: broadcast, local training, fold, checkpoint.
    rounds: int = Field(1, ge=1)
    # Optimizer steps each selected site takes per round.
    local_steps: int = Field(1, ge=1)
    # Live sites a round needs before it opens, the smallest draw, and the quorum (uploads
    # a round closes with at its deadline: this or the draw, the fewer). None:
    # ceil(fraction_fit x num_clients), every site at fraction_fit 1.0
    # (docs/explanation/site-sampling.md).
    min_sites: int | None = Field(None, ge=1)
    # The site ids allowed to join (one per client, data.partitioning.num_clients of
    # them), when no partition manifest names them; None: site-0 .. site-K-1 under mutual
    # TLS. Left out of the dump when unset: existing experiments keep their hashes.
    sites: list[SiteId] | None = Field(None, exclude_if=lambda v: v is None)
    # Seconds a round stays open for uploads once opened.
    round_timeout_s: float = Field(3600.0, gt=0)
    # Fraction of the live sites drawn to train each round, rounded up (at least
    # min_sites), seeded by partitioning.seed and the round.
    fraction_fit: float = Field(1.0, gt=0, le=1)
    # Norm clip per update (None: off).
    clip_update_norm: float | None = Field(None, gt=0)
    # Refuse from the fold an update whose L2 norm (as sent, before clipping) exceeds
    # this many times the median norm of the round's other updates (None: off). Applied
    # when the round has another update with a norm above 0. Honest non-IID sites of one
    # round differ by small factors (they train the same steps from the same global);
    # 100 is far above that and far below a poisoned update (docs/explanation/fault-model.md).
    max_update_norm_ratio: float | None = Field(
        MAX_UPDATE_NORM_RATIO, gt=1, exclude_if=lambda v: v == MAX_UPDATE_NORM_RATIO
    )
    # Refuse from the fold an update whose L2 norm exceeds this (None: no absolute bound).
    max_update_norm: float | None = Field(None, gt=0, exclude_if=lambda v: v is None)

    @model_validator(mode="after")
    def _runtime_mode(self) -> FLConfig:
        modes = _runtime_modes(self.execution) or ()
        if bool(modes) == (self.runtime_mode is None):
            raise ValueError(
                f"fl.runtime_mode is {self.runtime_mode!r} with execution {self.execution!r}: "
                f"{_runtime_mode_rule()}"
            )
        if self.runtime_mode is not None and self.runtime_mode not in modes:
            raise ValueError(
                f"fl.runtime_mode is {self.runtime_mode!r} with execution {self.execution!r}, "
                f"which takes {' or '.join(modes)}"
            )
        return self


# ---------------------------------------------------------------------------- privacy
class AdaptiveClippingConfig(_Strict):
    """Quantile clipping (Andrew et al., 2021): the clip norm follows the target quantile
    of the sites' update norms, C <- C * exp(-learning_rate * (b - target_quantile)),
    where b, the fraction of the round's updates within C, is itself noised (a Gaussian
    of count_noise_multiplier / the round's sites) and charged to the accountant."""

    target_quantile: float = Field(0.5, gt=0, lt=1)
    learning_rate: float = Field(0.2, gt=0, le=10)
    # The noise of the clipped count, in counts (Andrew et al. suggest sites / 20). The
    # update's noise is raised to keep privacy.noise_multiplier the whole round's:
    # (sigma^-2 - (2 * count_noise_multiplier)^-2)^(-1/2), so it must exceed sigma / 2.
    count_noise_multiplier: float = Field(gt=0)


class SecureAggregationConfig(_Strict):
    """Pairwise-masked uploads (Bonawitz et al., 2017): the server learns only the round's
    weighted sum (docs/privacy.md)."""

    # Shares of a site's self-mask seed needed to unmask around it; None:
    # ceil(2/3 of the round's sites), so a third may drop out after uploading.
    threshold: int | None = Field(None, ge=2)
    # The largest |delta| element a site encodes, before its weight (elements past it
    # are clipped, and the site logs how many: secagg.clipped). It and the round's sites
    # fix the fixed-point scale of Z_2^32 (common/secagg.py): the weighted sum stays
    # within it. Under DP pick it above the clipped, noised elements (a few sigma x C).
    max_abs: float = Field(1.0, gt=0, le=1e6)
    # mechanism gaussian, mode central: who adds the Gaussian noise. central: the server,
    # to the unmasked sum. distributed: each site a 1/K share of its variance before
    # masking, so the server never sees the sum without noise either.
    noise: Literal["central", "distributed"] = "central"
    # Seconds the server waits for the sites' unmasking answers once the uploads are in.
    unmask_timeout_s: float = Field(120.0, gt=0)


class PrivacyConfig(_Strict):
    """Differential privacy and secure aggregation (docs/privacy.md). Left out of the
    dump when off: existing experiments keep their hashes."""

    # gaussian: DP-FedAvg (McMahan et al., 2018). none: no noise (secure aggregation may
    # still be on).
    mechanism: Literal["none", "gaussian"] = "none"
    # central: sites' updates are clipped and the server noises their sum (each site's
    # privacy against whoever sees the released model). local: each site clips and
    # noises its own update before upload, for a server it does not trust, and runs its
    # own accountant.
    mode: Literal["central", "local"] = "central"
    # L2 bound of a site's update (the starting bound under adaptive clipping).
    clip_norm: float | None = Field(None, gt=0)
    adaptive_clipping: AdaptiveClippingConfig | None = None
    # The noise's standard deviation over the clip norm (sigma).
    noise_multiplier: float | None = Field(None, ge=0)
    # The delta of the (epsilon, delta) reported; epsilon the budget (None: no budget):
    # the run stops before a round that would pass it.
    target_delta: float | None = Field(None, gt=0, lt=1)
    target_epsilon: float | None = Field(None, gt=0)
    # Google dp-accounting's Renyi-DP accountant, or its privacy-loss-distribution one.
    accountant: Literal["rdp", "pld"] = "rdp"
    secure_aggregation: SecureAggregationConfig | None = None

    @property
    def gaussian(self) -> bool:
        return self.mechanism == "gaussian"

    @property
    def central(self) -> bool:
        """Central DP: the server (or, distributed, the sites' shares) noises the sum."""
        return self.gaussian and self.mode == "central"

    @property
    def local(self) -> bool:
        return self.gaussian and self.mode == "local"

    @property
    def secagg(self) -> bool:
        return self.secure_aggregation is not None

    @property
    def sites_clip(self) -> bool:
        """Whether the sites clip their own update (the server cannot see it: local DP,
        or secure aggregation); else the server clips."""
        return self.local or (self.gaussian and self.secagg)

    @model_validator(mode="after")
    def _check(self) -> PrivacyConfig:
        knobs = {
            "clip_norm": self.clip_norm,
            "noise_multiplier": self.noise_multiplier,
            "target_delta": self.target_delta,
        }
        if self.mechanism == "none":
            extra = [k for k, v in knobs.items() if v is not None]
            extra += [k for k in ("adaptive_clipping", "target_epsilon") if getattr(self, k)]
            if extra or self.mode != "central":
                extra += ["mode"] if self.mode != "central" else []
                raise ValueError(
                    f"privacy.{', privacy.'.join(extra)}: only with mechanism gaussian, and "
                    "the mechanism is none: set privacy.mechanism: gaussian or leave them out"
                )
            return self
        missing = [k for k, v in knobs.items() if v is None]
        if missing:
            raise ValueError(
                f"privacy.mechanism gaussian needs privacy.{', privacy.'.join(missing)}: "
                "clip_norm (the L2 bound of an update), noise_multiplier (sigma, the "
                "noise over the bound; `decent-vla run --dry-run` prints the epsilon it "
                "costs) and target_delta (below 1 / the number of sites)"
            )
        a = self.adaptive_clipping
        if a is not None:
            if self.mode == "local":
                raise ValueError(
                    "privacy.adaptive_clipping is central: the server privatizes the sites' "
                    "clipped count; with mode local each site keeps its own clip_norm"
                )
            sigma = self.noise_multiplier or 0.0
            if not sigma > 0 or not a.count_noise_multiplier > sigma / 2:
                raise ValueError(
                    f"privacy.adaptive_clipping.count_noise_multiplier "
                    f"({a.count_noise_multiplier:g}) must exceed noise_multiplier / 2 "
                    f"({sigma / 2:g}) and noise_multiplier must be above 0: the update's "
                    "noise is raised so the round as a whole keeps noise_multiplier"
                )
        sa = self.secure_aggregation
        if sa is not None and a is not None:
            raise ValueError(
                "privacy.adaptive_clipping needs each update's norm against the clip, which "
                "the server does not see under privacy.secure_aggregation: give a fixed "
                "privacy.clip_norm (the sites clip to it before masking)"
            )
        if sa is not None and sa.noise == "distributed" and self.mode != "central":
            raise ValueError(
                "privacy.secure_aggregation.noise distributed shares central DP's noise "
                "among the sites; with mode local each site adds all of its own already"
            )
        return self


def _privacy_off(v: PrivacyConfig) -> bool:
    return v == PrivacyConfig()


# ---------------------------------------------------------------------------- eval
LiberoSuite = Literal["libero_spatial", "libero_object", "libero_goal", "libero_10"]
LIBERO_SUITES: tuple[LiberoSuite, ...] = (
    "libero_spatial",
    "libero_object",
    "libero_goal",
    "libero_10",
)


class LiberoBenchmarkConfig(_Strict):
    name: Literal["libero"] = "libero"
    suites: list[LiberoSuite] = Field(default_factory=lambda: list(LIBERO_SUITES))


class EvalConfig(_Strict):
    benchmark: LiberoBenchmarkConfig | None = None
    # Episodes per task (paper Sec. IV-A: 10; the released pi0.5 checkpoint's row: 50).
    n_episodes_per_task: int = Field(10, ge=1)
    # 0: no evaluation during the experiment.
    every_n_rounds: int = Field(0, ge=0)
    # Actions executed from each predicted chunk before replanning (paper: 10, GR00T 16).
    replan_steps: int | None = Field(None, ge=1)
    # Square camera images the simulator renders, in pixels (LIBERO's data: 256).
    image_size: int = Field(256, ge=16)
    # Score each site's own model (the shared scope plus its personal remainder) on the
    # tasks the site owns, instead of the server's model on every task (paper Table III).
    personalized: bool = False
    # An evaluation-only experiment: `decent-vla run` scores backend.pretrained as it is,
    # with no federation (paper Table I's pi0.5 centralized row is the released LIBERO
    # checkpoint at 50 episodes per task). Its results are the run's round 0.
    only: bool = False
    # Which tasks (SUITE[:ID[-ID]], comma-separated; default: every task of the benchmark)
    # and the steps an episode may take (default: the suite's own limit).
    tasks: str | None = None
    max_steps: int | None = Field(None, ge=1)


# ---------------------------------------------------------------------------- codecs
def _is_bf16(v: Any) -> bool:
    return getattr(v, "name", None) == "bf16"


class Bf16CodecConfig(PluginConfig):
    """The float32 delta rounded to bfloat16 (nearest even): lossless for the fold."""

    name: Literal["bf16"] = "bf16"


class _BlockQuantConfig(PluginConfig):
    # Elements per block, each with its own float32 absmax scale: a power of two from
    # 64 to 4096 (bitsandbytes uses 64 for NF4 and 256 to 4096 for 8-bit; NVFlare 64).
    block_size: int = Field(256, ge=64, le=4096)
    # Code delta + the residual kept from the last round, and keep what the code lost
    # for the next (Seide et al., 2014; Karimireddy et al., 2019), in the site's state
    # directory (client/residual.py).
    error_feedback: bool = True

    @model_validator(mode="after")
    def _power_of_two(self) -> _BlockQuantConfig:
        b = self.block_size
        if b & (b - 1):
            raise ValueError(f"block_size {b} is not a power of two; valid: 64, 128, ..., 4096")
        return self


class Int8CodecConfig(_BlockQuantConfig):
    """Block-wise absmax int8: 1 byte per element plus a scale per block."""

    name: Literal["int8"] = "int8"


class Int4CodecConfig(_BlockQuantConfig):
    """Block-wise absmax int4 (-7..7): half a byte per element plus a scale per block."""

    name: Literal["int4"] = "int4"


class Nf4CodecConfig(_BlockQuantConfig):
    """QLoRA's NF4 code book, block-wise absmax: half a byte per element."""

    name: Literal["nf4"] = "nf4"
    block_size: int = Field(64, ge=64, le=4096)


class TopKCodecConfig(PluginConfig):
    """The largest ``fraction`` of each block's magnitudes, as uint16 offsets and
    bfloat16 values (4 bytes per kept element)."""

    name: Literal["topk"] = "topk"
    # Of each block's elements, the share sent: k = ceil(fraction x block_size).
    fraction: float = Field(0.01, gt=0, le=1)
    # Elements per block (power of two, 64 to 65536): offsets are uint16 within a block.
    block_size: int = Field(4096, ge=64, le=65536)
    # As for int8: keep what was not sent for the next round.
    error_feedback: bool = True

    @model_validator(mode="after")
    def _power_of_two(self) -> TopKCodecConfig:
        b = self.block_size
        if b & (b - 1):
            raise ValueError(f"block_size {b} is not a power of two; valid: 64, 128, ..., 65536")
        return self


# ---------------------------------------------------------------------------- transfer
# transfer.upload_window_bytes' old fixed default (common/wire.py says why;
# common/link_sizing.py sizes it now, 1-16 MiB).
UPLOAD_WINDOW_BYTES = 4 * MiB
# transfer.chunk_size_bytes' field default: every experiment's chunk before the sizing
# (common/link_sizing.py), and what a checkpoint or pin that records none was cut in.
LEGACY_CHUNK_SIZE_BYTES = 4 * MiB


class TransferConfig(_Strict):
    # Set by ExperimentConfig under privacy.secure_aggregation (not a YAML key: the
    # privacy section says it): the delta stream is then masked words.
    _masked: bool = PrivateAttr(False)
    # Set by ExperimentConfig when chunk_size_bytes was left unset and sized from the
    # sites to other than the field's default (common/link_sizing.py).
    _chunk_sized: bool = PrivateAttr(False)
    # Raw bytes per chunk of every stream; each chunk is compressed, checksummed and
    # committed on its own, and a broken transfer resumes at the chunk it lacks. Unset:
    # sized from the experiment's sites (common/link_sizing.py): 4 MiB up to 8 sites,
    # 2 MiB at 16, 1 MiB from 32 on, since the server holds one chunk per open upload.
    # The sized value is part of the dump, so an experiment of up to 8 sites hashes as
    # it did when the default was a fixed 4 MiB.
    chunk_size_bytes: int = Field(LEGACY_CHUNK_SIZE_BYTES, ge=4096, le=MAX_CHUNK_SIZE_BYTES)
    # Each chunk's compression: zstd over its byte planes (the smallest on bf16 deltas),
    # plain zstd, or none.
    compression: Literal["none", "zstd", "zstd_byte_shuffle"] = "zstd_byte_shuffle"
    # None: zstd tuned for float byte planes (fastest, and smallest on bf16 deltas);
    # a number: that standard zstd level (negative levels trade size for speed).
    zstd_level: int | None = Field(None, ge=-7, le=19)
    # How far each site's upload may run ahead of what the server has read (its HTTP/2
    # stream window, common/wire.py). A link moves at most this much per round trip, so
    # it should cover the sites' bandwidth-delay product (1 Gbit/s at 40 ms RTT: 5 MB).
    # Each open upload may hold this much in the server's memory. None: sized from the
    # server's memory, 32 MiB shared by the experiment's sites within 1-16 MiB (2 sites:
    # 16 MiB; 8: 4 MiB; 32 or more: 1 MiB; common/link_sizing.py). Both windows are left
    # out of the dump when unset: the hash of an experiment that does not set them stays
    # what it was, and a site of the previous version (which refuses keys it does not
    # know) still takes its config.
    upload_window_bytes: int | None = Field(
        None, ge=64 * 1024, le=256 * MiB, exclude_if=lambda v: v is None
    )
    # How far the server's download may run ahead of what a site has read (the site's
    # HTTP/2 window). None: sized by the site from its path (two bandwidth-delay products
    # of its unary calls' RTT and its downloads' rate, 4-16 MiB; below 8 MiB gRPC's
    # bandwidth-delay probe, which is slow to grow over a round's burst: at 1 Gbit/s and
    # 40 ms RTT a 13.4 MB download took 0.21 s against 0.16 s with 16 MiB fixed). A
    # number: fixed there; behind a slow link the server holds up to this much per
    # download it sends (2 sites at 100 Mbit/s: +13 MB peak RSS for 16 MiB against the
    # probe).
    download_window_bytes: int | None = Field(
        None, ge=64 * 1024, le=256 * MiB, exclude_if=lambda v: v is None
    )
    # How a delta becomes wire elements, a codec plugin (common/plugins.py): bf16, today's
    # lossless one, or a lossy codec (int8, int4, nf4, topk: common/delta_codecs.py) with
    # its own keys. A name alone (``delta_codec: int8``) takes the codec's defaults. Left
    # out of the dump at its default, like the windows above.
    delta_codec: SerializeAsAny[PluginConfig] = Field(
        default_factory=lambda: Bf16CodecConfig(), exclude_if=_is_bf16
    )
    # The same codecs for the round's global (the master as the sites get it); the master
    # itself stays float32. Error feedback does not apply (each round sends the model, not
    # a step), nor does top-k (it would zero the model's other weights).
    broadcast_codec: SerializeAsAny[PluginConfig] = Field(
        default_factory=lambda: Bf16CodecConfig(), exclude_if=_is_bf16
    )

    @model_validator(mode="before")
    @classmethod
    def _codec_names(cls, data: Any) -> Any:
        # ``delta_codec: int8`` is ``delta_codec: {name: int8}``.
        if isinstance(data, dict):
            data = dict(data)
            for key in ("delta_codec", "broadcast_codec"):
                if isinstance(data.get(key), str):
                    data[key] = {"name": data[key]}
        return data

    @model_validator(mode="after")
    def _broadcast_codec(self) -> TransferConfig:
        bc = self.broadcast_codec
        if getattr(bc, "error_feedback", False):
            if "error_feedback" in bc.model_fields_set:
                raise ValueError(
                    "transfer.broadcast_codec takes no error_feedback: each round broadcasts "
                    "the model itself, so there is no residual to carry (valid: false)"
                )
            # A lossy codec's default is for deltas; the broadcast never feeds back.
            object.__setattr__(
                self, "broadcast_codec", bc.model_copy(update={"error_feedback": False})
            )
        if self.broadcast_codec.name == "topk":
            raise ValueError(
                "transfer.broadcast_codec: topk would zero all but a fraction of the model's "
                "weights; valid for the broadcast: bf16, int8, int4, nf4"
            )
        return self

    def codec(self, kind: str) -> Any:
        """The lossy codec of the ``delta`` or ``broadcast`` stream (common/delta_codecs.py
        BlockCodec), or None for lossless bfloat16. Under secure aggregation the delta
        stream is masked 32-bit words (common/masked_codec.py)."""
        from dvla.common.plugins import build_codec

        if kind == "delta" and self._masked:
            from dvla.common.masked_codec import MASKED

            return MASKED

        return build_codec(self.delta_codec if kind == "delta" else self.broadcast_codec)


class ServerConfig(_Strict):
    # Round checkpoints kept on disk; older ones go once a newer one is written.
    keep_checkpoints: int = Field(3, ge=1)
    # Seconds a site's lease lasts without a heartbeat or request.
    lease_s: float = Field(120.0, gt=0)
    # After the last round: seconds to wait for sites to learn the experiment is done
    # (every site of the round log and of the last round, also after a restart).
    done_grace_s: float = Field(30.0, ge=0)
    # Transfer streams open at once that have not yet named a site holding a session,
    # all peers together (identified streams are bounded per site: one upload, one
    # download). The server's 256 worker threads stay free for sites.
    max_unidentified_streams: int = Field(128, ge=2, le=1024)
    # A stream that sends (or takes) nothing for this long before its first message is
    # cut off: its worker thread is freed for honest sites.
    stream_first_message_s: float = Field(30.0, gt=0)
    # The same between messages, once the first has come. A site bounds its own
    # uploads by it too: one that moves nothing for this long is cancelled and resumed.
    stream_stall_s: float = Field(120.0, gt=0)


class ScopePinConfig(_Strict):
    """The federated scope, pinned in the experiment file (`decent-vla pin` writes it).

    The server checks every registrant against it, so no site, the first included, can
    define the scope: a site with another manifest or other initial weights is refused.
    """

    # SHA-256 of the scope's manifest (tensor names, shapes and dtypes in stream order).
    manifest_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    # Tensors and parameters in the scope.
    num_tensors: int = Field(ge=1)
    num_params: int = Field(ge=1)
    # The stream digest of the initial float32 scope (transfer.chunk_size_bytes chunks).
    initial_sha256: str | None = Field(None, pattern=r"^[0-9a-f]{64}$")
    # The chunk size initial_sha256 was taken with (the digest follows the chunks). A pin
    # without it is from before `decent-vla pin` wrote it: 4 MiB, or the experiment's own
    # transfer.chunk_size_bytes. Left out of the dump when unset.
    chunk_size_bytes: int | None = Field(
        None, ge=4096, le=MAX_CHUNK_SIZE_BYTES, exclude_if=lambda v: v is None
    )


class ExperimentConfig(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
    # experiment_model narrows it to the union of the installed policies' models.
    backend: SerializeAsAny[PluginConfig]
    # The dataset and how it is split across the sites.
    data: DataConfig = DataConfig()
    # A factory: an FLConfig checks its runtime against the installed plugins, which are
    # not looked up at import time.
    fl: FLConfig = Field(default_factory=FLConfig)
    # LIBERO evaluation during the federation, or instead of it (eval.only).
    eval: EvalConfig = EvalConfig()
    # How the scope's streams are cut, compressed and paced on the wire.
    transfer: TransferConfig = TransferConfig()
    # The aggregation server's checkpoints, leases and stream bounds.
    server: ServerConfig = ServerConfig()
    # Differential privacy and secure aggregation (off: left out of the dump).
    privacy: PrivacyConfig = Field(default_factory=PrivacyConfig, exclude_if=_privacy_off)
    scope_pin: ScopePinConfig | None = None

    @model_validator(mode="before")
    @classmethod
    def _aliases(cls, data: Any) -> Any:
        return normalize_experiment(data)

    @property
    def num_clients(self) -> int:
        return self.data.partitioning.num_clients

    @property
    def min_sites(self) -> int:
        """fl.min_sites, or its default: the draw of a full federation
        (server/sampling.py says what it bounds)."""
        if self.fl.min_sites is not None:
            return self.fl.min_sites
        return max(1, fraction_of(self.fl.fraction_fit, self.num_clients))

    @model_validator(mode="after")
    def _cross_checks(self) -> ExperimentConfig:
        if self.fl.min_sites is not None and self.fl.min_sites > self.num_clients:
            raise ValueError(
                f"fl.min_sites ({self.fl.min_sites}) exceeds "
                f"data.partitioning.num_clients ({self.num_clients})"
            )
        self._check_sites()
        self._check_site_sources()
        self._check_privacy()
        self._size_chunks()
        self._check_pin_chunks()
        if self.privacy.secagg and not self.transfer._masked:
            masked = self.transfer.model_copy()
            masked._masked = True
            object.__setattr__(self, "transfer", masked)  # frozen: set once, here
        if isinstance(self.backend, LerobotBackendConfig) and self.data.any_source is None:
            raise ValueError(
                "data.repo_id is required for the lerobot backend "
                "(a hub repo id or a local LeRobotDataset path; with scheme site_owned, "
                "data.site_sources may name each site's instead)"
            )
        return self

    def _size_chunks(self) -> None:
        """transfer.chunk_size_bytes, left unset: sized from the sites (frozen: set once,
        here, before anything reads it)."""
        if "chunk_size_bytes" in self.transfer.model_fields_set:
            return
        sized = chunk_size_for(self.num_clients)
        if sized != self.transfer.chunk_size_bytes:
            transfer = self.transfer.model_copy(update={"chunk_size_bytes": sized})
            transfer._chunk_sized = True
            object.__setattr__(self, "transfer", transfer)

    def _check_pin_chunks(self) -> None:
        """A pinned initial digest can only match streams cut as it was taken."""
        pin, t = self.scope_pin, self.transfer
        if pin is None or pin.initial_sha256 is None:
            return
        if pin.chunk_size_bytes is None:
            if not t._chunk_sized:  # cut as the experiment file says, as when it was pinned
                return
            raise ValueError(
                "scope_pin.initial_sha256 was taken in 4 MiB chunks (a pin without "
                "scope_pin.chunk_size_bytes is from an earlier version); this experiment, "
                f"which sets no transfer.chunk_size_bytes, gets {t.chunk_size_bytes} from its "
                f"{self.num_clients} sites, so no site would match it: set "
                f"transfer.chunk_size_bytes: {LEGACY_CHUNK_SIZE_BYTES}, or run `decent-vla "
                "pin` again"
            )
        if pin.chunk_size_bytes != t.chunk_size_bytes:
            raise ValueError(
                f"scope_pin.initial_sha256 was taken in {pin.chunk_size_bytes}-byte chunks "
                f"(scope_pin.chunk_size_bytes) and this experiment cuts its streams in "
                f"{t.chunk_size_bytes} (transfer.chunk_size_bytes), so no site would match "
                f"it: set transfer.chunk_size_bytes: {pin.chunk_size_bytes}, or run "
                "`decent-vla pin` again"
            )

    def _check_privacy(self) -> None:
        from dvla.common.plugins import registry

        p = self.privacy
        if p == PrivacyConfig():
            return
        found = registry().find("strategy", self.fl.strategy.name)
        if found is not None and found.spec.single_updates:
            what = "secure aggregation" if p.secagg else "differential privacy"
            why = (
                "the server learns only the round's sum"
                if p.secagg
                else "the noise is added to the sum of clipped updates, whose sensitivity "
                "a single-update rule does not bound"
            )
            raise ValueError(
                f"fl.strategy {self.fl.strategy.name} reads every site's update, which "
                f"{what} refuses: {why}; use a mean-based strategy (fedavg, fedprox, "
                "fedavgm, fedadam, fedyogi, fedadagrad)"
            )
        if p.gaussian and self.fl.clip_update_norm is not None:
            raise ValueError(
                "fl.clip_update_norm and privacy.clip_norm both clip the updates: with "
                "privacy.mechanism gaussian leave fl.clip_update_norm out"
            )
        explicit = [
            k
            for k in ("clip_update_norm", "max_update_norm", "max_update_norm_ratio")
            if k in self.fl.model_fields_set and getattr(self.fl, k) is not None
        ]
        if p.central and not p.secagg and explicit:
            raise ValueError(
                f"fl.{', fl.'.join(explicit)} would leave updates out of a DP round by their "
                "norm, which depends on the data past the clip's bound: with privacy.mode "
                "central privacy.clip_norm bounds every update; leave them out"
            )
        if not p.secagg:
            return
        bounds = [
            k
            for k in ("clip_update_norm", "max_update_norm", "max_update_norm_ratio")
            if k in self.fl.model_fields_set and getattr(self.fl, k) is not None
        ]
        if bounds:
            raise ValueError(
                f"fl.{', fl.'.join(bounds)} need each site's update, which the server never "
                "sees under privacy.secure_aggregation: leave them out (each site's field "
                "element bound, secure_aggregation.max_abs, bounds its influence instead)"
            )
        if self.transfer.delta_codec.name != "bf16":
            raise ValueError(
                f"transfer.delta_codec {self.transfer.delta_codec.name} cannot carry "
                "secure aggregation's masked field elements (uniform 32-bit words, which "
                "nothing compresses): leave transfer.delta_codec at bf16"
            )
        draw = max(fraction_of(self.fl.fraction_fit, self.num_clients), self.min_sites)
        if draw < 2:
            raise ValueError(
                f"privacy.secure_aggregation with {draw} site per round hides nothing (the "
                "sum is the update): draw at least 2 (fl.fraction_fit, fl.min_sites, "
                "data.partitioning.num_clients)"
            )
        t = p.secure_aggregation.threshold if p.secure_aggregation else None
        if t is not None and t > draw:
            raise ValueError(
                f"privacy.secure_aggregation.threshold {t} exceeds the {draw} sites a round "
                f"draws: no round could unmask; valid: 2 .. {draw}, or leave it out "
                "(ceil(2/3 of the round's sites))"
            )

    def _check_site_sources(self) -> None:
        sources = self.data.site_sources
        if not sources:
            return
        if self.fl.sites is None:
            ids = [f"site-{k}" for k in range(self.num_clients)]
            unknown = sorted(set(sources) - set(ids))
            if unknown:
                raise ValueError(
                    f"data.site_sources names {', '.join(unknown)}; the sites are "
                    f"{', '.join(ids)} (or list them in fl.sites)"
                )
        if self.fl.execution not in ("local", "grpc"):
            raise ValueError(
                f"data.site_sources is read by the sites decent-vla starts (execution local) "
                f"or named by each remote site's --data (grpc); under {self.fl.execution!r} "
                "every site trains on data.repo_id: leave data.site_sources out"
            )

    def _check_sites(self) -> None:
        sites = self.fl.sites
        if sites is None:
            return
        if len(set(sites)) != len(sites) or len(sites) != self.num_clients:
            raise ValueError(
                f"fl.sites lists {len(sites)} ids ({len(set(sites))} distinct); it must name "
                f"each of the data.partitioning.num_clients ({self.num_clients}) sites once"
            )
        if self.data.repo_id is not None and self.data.partitioning.scheme != "site_owned":
            raise ValueError(
                "fl.sites is set, but the partition of data.repo_id names the sites "
                "(site-0 .. site-K-1): leave fl.sites out, or use scheme site_owned"
            )
        unknown = sorted(set(self.data.site_sources or {}) - set(sites))
        if unknown:
            raise ValueError(
                f"data.site_sources names {', '.join(unknown)}, which fl.sites does not list "
                f"(fl.sites: {', '.join(sites)})"
            )

    def canonical_json(self) -> str:
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def config_hash(self) -> str:
        """SHA-256 of the resolved config: two runs with one hash ran the same experiment."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


class ConfigError(ValueError):
    """A config file that cannot be used; the message names the field and the valid values."""


def _choice(models: list[type[BaseModel]]) -> Any:
    """The discriminated union of plugin config models (one model needs no union)."""
    if len(models) == 1:
        return models[0]
    return Annotated[Union[tuple(models)], Field(discriminator="name")]  # noqa: UP007


def _names(names: tuple[str, ...]) -> Any:
    return Literal[names]


def _lerobot_policies(model: type[BaseModel], reg: Registry) -> type[BaseModel]:
    """The lerobot backend's model with ``policy`` narrowed to the lerobot policies
    ``reg`` holds; any other backend's model as it is."""
    from dvla.common.plugins import LerobotPolicyPlugin

    names = tuple(p.name for p in reg.of("policy") if isinstance(p.spec, LerobotPolicyPlugin))
    if not (issubclass(model, LerobotBackendConfig) and names):
        return model
    narrowed: type[BaseModel] = create_model(
        model.__name__,
        __base__=model,
        __module__=__name__,
        __doc__=model.__doc__,
        policy=(_names(names), model.model_fields["policy"].default),
    )
    return narrowed


def _assemble(reg: Registry) -> type[ExperimentConfig]:
    """ExperimentConfig with each plugin field narrowed to what ``reg`` holds."""
    from dvla.common.plugins import PolicyPlugin

    strategies = [p.spec.config for p in reg.of("strategy")]
    # The backends (backend.name); the lerobot policies narrow backend.policy instead.
    policies = [p.spec.config for p in reg.of("policy") if isinstance(p.spec, PolicyPlugin)]
    codecs = [p.spec.config for p in reg.of("codec")]
    runtimes = reg.names("runtime")
    for kind, found in (("strategy", strategies), ("policy", policies), ("codec", codecs)):
        if not found:
            raise ConfigError(f"no {kind} plugin is installed: reinstall decent-vla")
    if not runtimes:
        raise ConfigError("no runtime plugin is installed: reinstall decent-vla")
    policies = [_lerobot_policies(m, reg) for m in policies]
    fl = create_model(
        "FLConfig",
        __base__=FLConfig,
        __module__=__name__,
        execution=(_names(runtimes), "local"),
        strategy=(_choice(strategies), FedAvgConfig()),
    )
    transfer = create_model(
        "TransferConfig",
        __base__=TransferConfig,
        __module__=__name__,
        delta_codec=(_choice(codecs), Field(default_factory=Bf16CodecConfig, exclude_if=_is_bf16)),
        broadcast_codec=(
            _choice(codecs),
            Field(default_factory=Bf16CodecConfig, exclude_if=_is_bf16),
        ),
    )
    model: type[ExperimentConfig] = create_model(
        "ExperimentConfig",
        __base__=ExperimentConfig,
        __module__=__name__,
        backend=(_choice(policies), ...),
        fl=(fl, fl()),
        transfer=(transfer, transfer()),
    )
    return model


_MODELS: dict[tuple[tuple[str, str, str], ...], type[ExperimentConfig]] = {}


def experiment_model(reg: Registry | None = None) -> type[ExperimentConfig]:
    """The experiment schema of the plugins in ``reg`` (default: those installed here).
    Every experiment file is validated by it; ``ExperimentConfig`` is its base, which
    every validated experiment is an instance of."""
    from dvla.common.plugins import registry

    reg = registry() if reg is None else reg
    key = tuple((p.kind, p.name, p.distribution) for p in reg)
    model = _MODELS.get(key)
    if model is None:
        model = _MODELS[key] = _assemble(reg)
    return model


@dataclass
class _Where:
    """An error's location as the user's YAML spells it, and the schema around it."""

    path: str = ""
    parent: type[BaseModel] | None = None  # the section holding the last key
    tags: dict[str, type[BaseModel]] | None = None  # choices when the last key is a union


def _model_of(annotation: Any) -> type[BaseModel] | None:
    for t in (annotation, *get_args(annotation)):
        if isinstance(t, type) and issubclass(t, BaseModel):
            return t
    return None


def _locate(loc: tuple[int | str, ...]) -> _Where:
    # pydantic puts the union member's tag in the loc (backend.lerobot.policy); the YAML
    # has no such key, so walk the schema and drop it (backend.policy).
    where, model = _Where(), _model_of(experiment_model())
    for item in loc:
        if where.tags is not None and str(item) in where.tags:
            model, where.tags = where.tags[str(item)], None
            continue
        if isinstance(item, int):
            where.path, model = f"{where.path}[{item}]", None
            continue
        where.path = f"{where.path}.{item}" if where.path else item
        where.parent, where.tags = model, None
        field = model.model_fields.get(item) if model is not None else None
        model = _model_of(field.annotation) if field is not None else None
        if field is not None and isinstance(field.discriminator, str):
            members = [m for m in get_args(field.annotation) if _model_of(m) is not None]
            where.tags = {m.model_fields[field.discriminator].default: m for m in members}
    return where


def _describe(e: Any, where: _Where) -> str:
    kind, value = e["type"], e.get("input")
    if kind == "extra_forbidden":
        valid = ", ".join(where.parent.model_fields) if where.parent is not None else "?"
        return f"unknown key (not part of the schema); valid keys here: {valid}"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        valid = ", ".join(where.tags or {})
        got = (
            f"unknown name {e['ctx']['tag']!r}" if kind == "union_tag_invalid" else "no name given"
        )
        return f"{got}; valid names: {valid}"
    if kind == "missing":
        return "required key is missing"
    msg = str(e["msg"]).removeprefix("Value error, ")
    if kind == "value_error" or value is None:
        return msg
    shown = (
        repr(value)
        if isinstance(value, str | int | float | bool)
        else (f"a {'mapping' if isinstance(value, dict) else type(value).__name__}")
    )
    return f"{msg} (got {shown})"


def _format_validation_error(source: str, err: ValidationError) -> str:
    # A default computed from another key (backend.pretrained from backend.policy) is not
    # tried once that key failed, which is reported on its own.
    errors = [e for e in err.errors() if e["type"] != "default_factory_not_called"]
    lines = [f"{source}: invalid experiment config ({len(errors)} error(s))"]
    for e in errors:
        where = _locate(tuple(e["loc"]))
        msg = _describe(e, where)
        # Cross-field checks of a whole section name their fields in the message already.
        lines.append(f"  - {where.path}: {msg}" if where.path else f"  - {msg}")
    return "\n".join(lines)


def parse_config(data: Any, source: str = "<config>") -> ExperimentConfig:
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: an experiment config is a YAML mapping, got {type(data).__name__}"
        )
    try:
        return experiment_model().model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(source, err)) from None


# An experiment file is a few KB; past this it is not one (a log or a dataset given by
# mistake), and parsing 50 MB of YAML takes half a minute before saying so.
MAX_CONFIG_BYTES = 1 << 20


def _config_text(p: Path) -> str:
    """The file's text; every way of not being a readable UTF-8 file is a ConfigError."""
    try:
        size = p.stat().st_size
        if p.is_file() and size > MAX_CONFIG_BYTES:
            raise ConfigError(
                f"{p}: {size:,} bytes is not an experiment config (at most "
                f"{MAX_CONFIG_BYTES:,} bytes; they are a few KB of YAML)"
            )
        raw = p.read_bytes()
    except OSError as err:
        raise ConfigError(f"cannot read experiment config {p}: {err.strerror}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        raise ConfigError(
            f"{p}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start}, "
            f"line {line}); an experiment config is a UTF-8 YAML file"
        ) from None


def _yaml_problem(err: yaml.YAMLError) -> str:
    """One line: PyYAML's own text spans several and quotes the source."""
    if isinstance(err, yaml.MarkedYAMLError) and err.problem_mark is not None:
        mark = err.problem_mark
        what = " ".join(s for s in (err.context, err.problem) if s)
        if "python/" in str(err.problem):
            what += " (!!python tags are not allowed)"
        return f"{what} at line {mark.line + 1}, column {mark.column + 1}"
    return " ".join(str(err).split())


def load_config(path: str | Path) -> ExperimentConfig:
    p = Path(path)
    text = _config_text(p)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{p}: not valid YAML: {_yaml_problem(err)}") from None
    except RecursionError:
        raise ConfigError(
            f"{p}: not valid YAML: nested too deeply (PyYAML's limit is a few hundred "
            "levels; an experiment config is a mapping a few levels deep)"
        ) from None
    if data is None:
        raise ConfigError(f"{p}: empty; an experiment config is a YAML mapping (name, backend...)")
    try:
        return parse_config(data, str(p))
    except RecursionError:
        raise ConfigError(f"{p}: nested too deeply to validate") from None


def export_json_schema(distributions: set[str] | None = None) -> dict[str, Any]:
    """The JSON schema of the installed plugins' experiments, or of those of
    ``distributions`` only (``{"decent-vla"}``: configs/schema.json, the built-ins')."""
    from dvla.common.plugins import Registry, registry

    reg = registry()
    if distributions is not None:
        reg = Registry(tuple(p for p in reg if p.distribution in distributions))
    return experiment_model(reg).model_json_schema()


if __name__ == "__main__":
    # `python -m dvla.common.config > configs/schema.json` regenerates the committed schema
    # (decent-vla's own plugins); `--installed` prints it with every installed plugin.
    # Run as __main__, this file is a second copy of the module: the plugins' models are
    # the installed module's, so its schema is the one exported.
    from dvla.common.config import export_json_schema as export

    dists = None if "--installed" in sys.argv[1:] else {"decent-vla"}
    print(json.dumps(export(dists), indent=2, sort_keys=True))
