"""A real lerobot VLA policy as a site's local trainer (the PolicyBackend contract).

One instance holds the site's policy, lerobot's pre/post-processors, its data shard, and
an optimizer and LR scheduler built from the policy's published fine-tuning preset
(``get_optimizer_preset`` / ``get_scheduler_preset``, grad-clip norm). The optimizer and
scheduler live across rounds, as in one long lerobot training run that the federation
interrupts to exchange the scope.

Per round the only whole-scope copy is the snapshot of the global taken once it is
received (needed for the delta and FedProx); the daemon reads the delta block by block
(``torch_scope.py``), and nothing is copied per step. FedProx adds
mu * (theta - theta_global) to the scope's gradients after backward, which is the
gradient of mu/2 ||theta - theta_global||^2 added to the loss, without a second pass over
the parameters in autograd.

Each step is lerobot-train's own (``lerobot_step.py``): ``update_policy`` with the
Accelerator lerobot-train builds, so mixed precision, clipping and, when the site runs as
several processes (``dvla-client --processes N``), data-parallel gradients are lerobot's.
``backend.batch_size`` is the batch of one optimizer step at the site, split evenly over
its processes (lerobot-train's ``--batch_size`` is per process), so a site's update does
not depend on how many devices it has.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from dvla.client.backend import TrainPlan, TrainResult
from dvla.client.backends import SiteData
from dvla.client.backends.lerobot_recipe import resolve_recipe
from dvla.client.backends.lerobot_step import LocalSteps, make_accelerator
from dvla.client.backends.torch_scope import FileSnapshot, LazyDelta, TorchScopeBlocks
from dvla.client.dataset import dataset_stats, load_metadata, load_shard, shard_feature_stats
from dvla.common import featstats, normalizer
from dvla.common.config import ExperimentConfig, LerobotBackendConfig
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import Manifest

PERSONAL_FILE = "personal.safetensors"
OPTIMIZER_FILE = "optimizer.pt"
PERSONAL_META = "personal.json"
NORMALIZER_FILE = "normalizer.json"


def _seed(*parts: object) -> int:
    digest = hashlib.sha256(":".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:4], "little")


def resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "backend.device is 'cuda' but torch sees no CUDA device; valid here: auto, cpu"
        )
    return device


def site_source(exp: ExperimentConfig, data: SiteData) -> tuple[str, str | None]:
    """(source, root) of a site's data: its own source, else the experiment's dataset."""
    if data.source is None or data.source == exp.data.repo_id:
        if exp.data.repo_id is None:
            raise ValueError("the site has no data source and data.repo_id is unset")
        return exp.data.repo_id, exp.data.root
    return data.source, None


def build_site_policy(
    cfg: LerobotBackendConfig, device: str, meta: Any = None
):  # -> (policy, pcfg, pre, post, layout)
    """The pretrained policy for ``cfg.scope`` fed by the dataset ``meta`` (its features,
    statistics and ``backend.rename_map``: lerobot_build), with adapters for LoRA."""
    from dvla.client.backends.lerobot_build import build_site_policy as build

    return build(cfg, device, meta, seed=_seed(cfg.seed, "lora"))


class LerobotBackend(TorchScopeBlocks):
    supports_proximal = True
    supports_step_correction = True

    def __init__(
        self, exp: ExperimentConfig, *, site_id: str, data: SiteData, state_dir: Path
    ) -> None:
        import torch

        cfg = exp.backend
        if not isinstance(cfg, LerobotBackendConfig):
            raise TypeError(f"LerobotBackend needs a lerobot backend config, got {cfg.name!r}")
        torch.set_num_threads(cfg.torch_threads)
        self.cfg, self.exp, self.site_id = cfg, exp, site_id
        self.name = f"lerobot/{cfg.policy}"
        self.state_dir = Path(state_dir)
        self.device = resolve_device(cfg.device)
        if self.device == "cuda" and "LOCAL_RANK" in os.environ:
            # One GPU per process of a data-parallel site: "cuda" is this rank's device.
            torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
        source, root = site_source(exp, data)
        meta = load_metadata(source, root)
        built = build_site_policy(cfg, self.device, meta)
        self.policy, self.pcfg, self.preprocessor, self.postprocessor, layout = built
        self.layout = layout
        self._scope_names = list(layout.scope)
        self._scope = list(layout.scope.values())
        # The round's global, on disk: in memory it was a second copy of the scope
        # (torch_scope.FileSnapshot). One file per rank of a multi-process site.
        rank = int(os.environ.get("RANK", "0")) if "LOCAL_RANK" in os.environ else 0
        name = "global.snapshot" if rank == 0 else f"global.rank{rank}.snapshot"
        self._global = FileSnapshot(self.state_dir / "snapshot" / name, self._scope)
        from lerobot.datasets.factory import resolve_delta_timestamps

        delta_timestamps = resolve_delta_timestamps(self.pcfg, meta)
        self.dataset = load_shard(source, root, data.episodes, delta_timestamps)
        # The partition's seeded hold-out (never trained on): the offline val metric.
        self.val_dataset = (
            load_shard(source, root, data.val_episodes, delta_timestamps)
            if data.val_episodes
            else None
        )
        self._episodes = data.episodes
        self._features = {
            k: tuple(int(d) for d in v["shape"]) for k, v in meta.features.items() if "shape" in v
        }
        self._rounds_trained = 0
        # The shard's statistics, sent at registration (server/feature_stats.py); the
        # normalizer in use is the dataset's until the server sends the pooled one, or
        # under data.normalization per_site this shard's own from the start.
        summaries = shard_feature_stats(self.dataset)
        self._feature_stats = featstats.encode(summaries)
        self._normalizer = normalizer.encode(dataset_stats(meta))
        self.normalizer_source = f"dataset {source}"
        if exp.data.normalization == "per_site":
            self.set_normalizer(featstats.to_lerobot(summaries), source="own shard")
        self._build_optimizer()
        self.last_losses: list[float] = []  # each step's loss, in order, of the last round

    # ------------------------------------------------------------------ optimizer
    def _build_optimizer(self) -> None:
        total_steps = max(1, self.exp.fl.rounds * self.exp.fl.local_steps)
        self.recipe = resolve_recipe(self.cfg, self.pcfg, total_steps)
        self.grad_clip_norm = self.recipe.grad_clip_norm
        optimizer = self.recipe.optimizer.build(self._optim_params())
        sched_cfg = self.recipe.scheduler
        scheduler = sched_cfg.build(optimizer, total_steps) if sched_cfg else None
        # lerobot-train's order: the Accelerator, then prepare(policy, optimizer, loader,
        # scheduler). The prepared policy is DDP-wrapped under several processes; the
        # scope, snapshot and personal state keep pointing at the same parameters.
        self.accelerator = make_accelerator(self.pcfg, self.device)
        self.processes = self.accelerator.num_processes
        if self.recipe.batch_size % self.processes:
            raise ValueError(
                f"backend.batch_size is {self.recipe.batch_size}, the batch of one optimizer "
                f"step at the site; it must split evenly over the site's {self.processes} "
                f"processes: use a multiple of {self.processes}"
            )
        self.batch_size = self.recipe.batch_size // self.processes  # per process
        objects = [self.policy, optimizer] + ([scheduler] if scheduler is not None else [])
        prepared = self.accelerator.prepare(*objects)
        self._model, self.optimizer = prepared[0], prepared[1]
        self.scheduler = prepared[2] if scheduler is not None else None
        self._loader, self._sampler = self._data_loader()
        self._steps = LocalSteps(
            self.accelerator,
            self._model,
            self.optimizer,
            self.scheduler,
            self._scope,
            self._global,
            batch_size=self.batch_size,
            num_frames=len(self.dataset),
            num_episodes=len(self.train_episodes()),
        )

    def _optim_params(self) -> list[Any]:
        """The policy's own parameter groups (e.g. GR00T's no-decay group), trainable only."""
        trainable = {id(p) for p in self.layout.trainable}
        groups = list(self.policy.get_optim_params())
        if groups and isinstance(groups[0], dict):
            out = [{**g, "params": [p for p in g["params"] if id(p) in trainable]} for g in groups]
            return [g for g in out if g["params"]]
        return [p for p in groups if id(p) in trainable]

    # ------------------------------------------------------------------ scope
    def manifest(self) -> Manifest:
        return self.layout.manifest

    def get_scope(self) -> dict[str, np.ndarray]:
        import torch

        # copy=True: a float32 CPU parameter's .numpy() would alias the live weights.
        return {
            n: p.detach().to("cpu", torch.float32, copy=True).numpy()
            for n, p in zip(self._scope_names, self._scope, strict=True)
        }

    def set_scope(self, values: dict[str, np.ndarray]) -> None:
        import torch

        missing = [n for n in self._scope_names if n not in values]
        if missing:
            raise KeyError(
                f"set_scope lacks {len(missing)} scope tensor(s), first "
                f"{missing[0]!r}; the manifest lists {len(self._scope_names)}"
            )
        with torch.no_grad():
            for name, param in zip(self._scope_names, self._scope, strict=True):
                value = np.asarray(values[name])
                if tuple(value.shape) != tuple(param.shape):
                    raise ValueError(
                        f"set_scope: {name!r} has shape {list(value.shape)}, the "
                        f"policy's is {list(param.shape)}"
                    )
                param.copy_(torch.from_numpy(np.ascontiguousarray(value, np.float32)))
        self.scope_received()  # the global as held here (rounded to the site dtype)

    def num_train_samples(self) -> int:
        return len(self.dataset)

    # ------------------------------------------------------------------ statistics
    def feature_stats(self) -> bytes:
        """featstats.encode of the training shard's features (RegisterRequest)."""
        return self._feature_stats

    def set_normalizer(self, stats: dict[str, dict[str, np.ndarray]], source: str) -> None:
        """Normalize with ``stats`` (the dataset's feature names) from now on: lerobot's
        ``hotswap_stats`` into the pre- and post-processor, under backend.rename_map."""
        from lerobot.processor.normalize_processor import hotswap_stats
        from lerobot.processor.rename_processor import rename_stats

        renamed = rename_stats(stats, dict(self.cfg.rename_map))
        self.preprocessor = hotswap_stats(self.preprocessor, renamed)
        self.postprocessor = hotswap_stats(self.postprocessor, renamed)
        self._normalizer = normalizer.encode(stats)
        self.normalizer_source = source
        from dvla.client import ranks

        group = ranks.current()  # rank 0 of a multi-process site: every rank swaps it
        if group is not None:
            group.post(ranks.NORMALIZER, (stats, source))

    def train_episodes(self) -> list[int]:
        eps = self.dataset.episodes
        return list(range(self.dataset.meta.total_episodes)) if eps is None else list(eps)

    def shard(self) -> ShardDeclaration:
        """The shard as loaded here: its train episodes, frames and the data's features."""
        return ShardDeclaration.of(self.train_episodes(), len(self.dataset), self._features)

    # ------------------------------------------------------------------ training
    def _data_loader(self):  # -> (prepared loader, its EpisodeAwareSampler)
        """lerobot-train's loader over the shard, prepared by the Accelerator (sharded over
        the site's processes); its sampler is re-seeded each round."""
        import torch
        from lerobot.datasets import EpisodeAwareSampler
        from lerobot.utils.collate import lerobot_collate_fn

        eps = self.dataset.meta.episodes
        sampler = EpisodeAwareSampler(
            eps["dataset_from_index"],
            eps["dataset_to_index"],
            episode_indices_to_use=self.dataset.episodes,
            drop_n_last_frames=getattr(self.pcfg, "drop_n_last_frames", 0),
            shuffle=True,
            absolute_to_relative_idx=self.dataset.absolute_to_relative_idx,
        )
        # drop_last (lerobot-train keeps the short last batch): every step of a round has
        # the recipe's batch, so a round's steps weigh the same at every site.
        loader = torch.utils.data.DataLoader(
            self.dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.cfg.num_workers,
            collate_fn=lerobot_collate_fn,
            drop_last=True,
            pin_memory=self.device == "cuda",
        )
        return self.accelerator.prepare_data_loader(loader), sampler

    def _batches(self, round_seed: int):
        """Batches of one round: a pure function of (seed, site, round), as after a restart."""
        import torch

        self._sampler.seed = round_seed
        self._loader.set_epoch(0)
        while True:
            yielded = False
            for batch in self._loader:  # the prepared loader moves to the next epoch itself
                yielded = True
                for key in self.dataset.meta.camera_keys:  # lerobot-train's uint8 -> [0, 1]
                    if key in batch and batch[key].dtype == torch.uint8:
                        batch[key] = batch[key].to(dtype=torch.float32) / 255.0
                yield batch
            if not yielded:
                raise ValueError(
                    f"the shard has {len(self.dataset)} frames, fewer than the batch "
                    f"of {self.batch_size * self.processes}; set a smaller backend.batch_size"
                )

    def train(self, plan: TrainPlan) -> TrainResult:
        import torch

        if plan.local_steps < 1:
            raise ValueError(f"plan.local_steps is {plan.local_steps}; it must be >= 1")
        from lerobot.utils.random_utils import set_seed

        round_seed = _seed(self.cfg.seed, self.site_id, plan.round)
        # lerobot-train's seeding (python, numpy, torch, CUDA), per round and the same on
        # every rank: the flow-matching noise and time draws of this round.
        set_seed(round_seed, accelerator=self.accelerator)
        batches = self._batches(round_seed)
        episodes: set[int] = set()
        correction = None
        if plan.step_correction is not None:
            correction = [
                torch.as_tensor(plan.step_correction[n], device=p.device).to(p.dtype)
                for n, p in zip(self._scope_names, self._scope, strict=True)
            ]
        if self.processes > 1 and self.accelerator.is_main_process:
            self._lead_ranks(plan)
        self._steps.set_proximal(plan.proximal_mu)
        steps = []
        t0 = time.perf_counter()
        try:
            for _ in range(plan.local_steps):
                batch = next(batches)
                episodes.update(int(e) for e in batch["episode_index"].reshape(-1).tolist())
                steps.append(
                    self._steps.step(self.preprocessor(batch), self.grad_clip_norm, correction)
                )
        finally:
            batches.close()
            self._loader.end()  # an epoch left part-way: off accelerate's active loaders
            self._steps.set_proximal(0.0)
        if self.device == "cuda":
            torch.cuda.synchronize()
        elapsed = max(time.perf_counter() - t0, 1e-9)
        self._rounds_trained += 1
        losses = self._across_ranks([s.loss for s in steps])
        self.last_losses = losses
        if self.processes > 1:
            from accelerate.utils import gather_object

            episodes = set().union(*gather_object([episodes]))
        metrics = {
            "train_loss": float(np.mean(losses)),
            "steps_per_s": plan.local_steps / elapsed,
            "grad_norm": float(np.mean([s.grad_norm for s in steps])),
            "lr": float(self.optimizer.param_groups[0]["lr"]),
            **self.validate(),
        }
        if self.processes > 1:
            metrics["processes"] = float(self.processes)
        lr_sum = sum(s.lr for s in steps)
        if self.device == "cuda":  # what a GPU site needs to size its batch (make gpu-smoke)
            metrics["gpu_peak_mem_bytes"] = float(torch.cuda.max_memory_allocated())
        # The FedAvg weight n_k is the size of the site's training shard (paper Sec. III),
        # not the frames this round drew: every site draws local_steps x batch of them.
        return TrainResult(
            delta=LazyDelta(self, {s.name: s.shape for s in self.layout.manifest.tensors}),
            num_samples=self.num_train_samples(),
            num_episodes=len(self.train_episodes()),
            metrics={**metrics, "episodes_seen": float(len(episodes))},
            lr_sum=lr_sum,
        )

    @property
    def scope_tensors(self) -> list[Any]:
        """The scope's parameters, in manifest order (what a multi-process site broadcasts)."""
        return self._scope

    def _lead_ranks(self, plan: TrainPlan) -> None:
        """Rank 0: the other ranks train this plan from the global received here."""
        from dvla.client import ranks

        group = ranks.current()
        if group is None:
            raise RuntimeError(
                f"this site process is rank 0 of {self.processes} but started no ranks; "
                "start a multi-process site with dvla-client --processes N"
            )
        group.post(ranks.TRAIN, plan)
        ranks.broadcast_scope(self._scope)

    def _across_ranks(self, values: list[float]) -> list[float]:
        """Each step's loss averaged over the site's processes (lerobot-train's "mean")."""
        if self.processes == 1:
            return values
        import torch

        t = torch.tensor(values, dtype=torch.float64, device=self.accelerator.device)
        return [float(v) for v in self.accelerator.reduce(t, reduction="mean").tolist()]

    def validate(self) -> dict[str, float]:
        """val_loss (and val_action_mse) on the held-out episodes; {} without a hold-out
        (and on ranks >= 1 of a multi-process site: rank 0 reports the site's)."""
        if self.val_dataset is None or not self.accelerator.is_main_process:
            return {}
        from dvla.client.validation import validation_metrics

        return validation_metrics(
            self.policy,
            self.preprocessor,
            self.val_dataset,
            batch_size=self.batch_size,
            device=self.device,
            autocast=self.accelerator.autocast,
        )

    # ------------------------------------------------------------------ personal state
    def save_personal(self, directory: Path) -> None:
        import torch
        from safetensors.torch import save_file

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        # Each file is written aside and renamed into place (never a half-written file),
        # the marker personal.json last. The three renames are not one atomic step.
        tensors = {n: p.detach().cpu().contiguous() for n, p in self.layout.personal.items()}
        save_file(tensors, str(directory / f"{PERSONAL_FILE}.tmp"))
        state = {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict() if self.scheduler else None,
        }
        torch.save(state, directory / f"{OPTIMIZER_FILE}.tmp")
        meta = {
            "backend": self.name,
            "scope": self.cfg.scope,
            "site_id": self.site_id,
            "scope_digest": self.layout.manifest.digest(),
            "rounds_trained": self._rounds_trained,
        }
        (directory / f"{PERSONAL_META}.tmp").write_text(json.dumps(meta, indent=1))
        # The normalizer this site trains with, for its personalized export (per_site).
        (directory / f"{NORMALIZER_FILE}.tmp").write_bytes(self._normalizer)
        for name in (PERSONAL_FILE, OPTIMIZER_FILE, NORMALIZER_FILE, PERSONAL_META):
            os.replace(directory / f"{name}.tmp", directory / name)

    def load_personal(self, directory: Path) -> bool:
        import torch
        from safetensors.torch import load_file

        directory = Path(directory)
        if not (directory / PERSONAL_META).is_file():
            return False
        meta = json.loads((directory / PERSONAL_META).read_text())
        if meta.get("scope_digest") != self.layout.manifest.digest():
            raise ValueError(
                f"{directory} holds personal state of scope {meta.get('scope')!r} "
                f"({meta.get('backend')}); this site federates "
                f"{self.cfg.scope!r} of {self.name}: remove it or fix the config"
            )
        tensors = load_file(str(directory / PERSONAL_FILE))
        if set(tensors) != set(self.layout.personal):
            raise ValueError(
                f"{directory / PERSONAL_FILE} holds {len(tensors)} tensors, the "
                f"personal part has {len(self.layout.personal)}"
            )
        with torch.no_grad():
            for name, param in self.layout.personal.items():
                param.copy_(tensors[name])
        state = torch.load(directory / OPTIMIZER_FILE, map_location=self.device, weights_only=True)
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler is not None and state["scheduler"] is not None:
            self.scheduler.load_state_dict(state["scheduler"])
        self._rounds_trained = int(meta.get("rounds_trained", 0))
        return True


def build_lerobot_backend(
    exp: ExperimentConfig, *, site_id: str, data: SiteData, state_dir: Path
) -> LerobotBackend:
    return LerobotBackend(exp, site_id=site_id, data=data, state_dir=state_dir)
