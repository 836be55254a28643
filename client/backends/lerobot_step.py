"""A site's local steps through lerobot-train's own machinery.

lerobot-train (``lerobot/scripts/lerobot_train.py``, lerobot 0.6.1) builds one
``accelerate.Accelerator``, prepares the policy, optimizer, scheduler and data loader with
it, and calls ``update_policy`` once per step: forward under the accelerator's autocast,
``accelerator.backward``, clipping, optimizer step, scheduler step, the policy's ``update``.
A site does the same, calling ``update_policy`` itself, unchanged; only the Accelerator's
construction is repeated here (``make_accelerator``), because lerobot keeps it inline in
``train()``.

What federation adds sits outside ``update_policy``, at points it leaves open:

- FedProx: a gradient hook on each scope parameter adds mu (theta - theta_global) to the
  gradient autograd computes, so ``update_policy`` clips and steps the proximal gradient.
  The hook runs before DDP averages a gradient, on every rank alike, so a data-parallel
  site gets mean(g) + mu (theta - theta_global), as one process does.
- SCAFFOLD's step correction: after ``update_policy``'s optimizer step, at that step's lr
  (read before the scheduler moves it).
- The scope's frozen parameters have ``requires_grad`` off and are not in the optimizer
  (``lerobot_scopes.freeze_unused``); ``update_policy``'s clip skips them (no gradient).
- The personal remainder trains like any parameter; it is only kept out of the upload.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dvla.client.backends.lerobot_recipe import lerobot_mixed_precision


def make_accelerator(pcfg: Any, device: str):  # -> accelerate.Accelerator
    """The Accelerator lerobot-train builds for policy config ``pcfg`` on ``device``.

    Under ``accelerate launch`` / torchrun (RANK, WORLD_SIZE, MASTER_ADDR in the
    environment) it joins the process group: gloo on CPU, NCCL on CUDA.
    """
    import torch
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState, PartialState
    from accelerate.utils import DistributedDataParallelKwargs

    kwargs: dict[str, Any] = {
        "step_scheduler_with_optimizer": False,
        "mixed_precision": lerobot_mixed_precision(pcfg, device),
        "kwargs_handlers": [DistributedDataParallelKwargs(find_unused_parameters=True)],
        "cpu": device == "cpu",
    }
    if device == "cuda":  # lerobot-train's process-wide CUDA settings
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
    try:
        return Accelerator(**kwargs)
    except ValueError as exc:
        # accelerate keeps one process-wide state. A site process trains one recipe, so
        # this only happens where one process builds sites of several recipes in turn
        # (tests, an in-process runtime); a data-parallel group is never reset.
        if "already been initialized" not in str(exc) or PartialState().num_processes > 1:
            raise
        AcceleratorState._reset_state(reset_partial_state=True)
        return Accelerator(**kwargs)


@dataclass
class StepResult:
    loss: float
    grad_norm: float
    lr: float  # the step's own learning rate, before the scheduler moved it


class LocalSteps:
    """Runs ``update_policy`` with the federation's hooks around it (see the module doc)."""

    def __init__(
        self,
        accelerator: Any,
        model: Any,  # the prepared policy (DDP-wrapped under several processes)
        optimizer: Any,
        scheduler: Any,
        scope: list[Any],
        snapshot: Any,  # torch_scope.FileSnapshot / MemorySnapshot of the global
        *,
        batch_size: int,
        num_frames: int,
        num_episodes: int,
    ) -> None:
        from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

        self.accelerator, self.model = accelerator, model
        self.optimizer, self.scheduler = optimizer, scheduler
        self.mu = 0.0  # FedProx's mu for the steps to come (0: plain local training)
        self._scope, self._snapshot = scope, snapshot
        self._hooks: list[Any] = []
        # The meters update_policy writes (lerobot-train's set, without its logging-only ones).
        meters = {
            "loss": AverageMeter("loss", ":.3f"),
            "grad_norm": AverageMeter("grdn", ":.3f"),
            "lr": AverageMeter("lr", ":0.1e"),
            "update_s": AverageMeter("updt_s", ":.3f"),
        }
        import torch

        if torch.cuda.is_available():
            meters["gpu_mem_gb"] = AverageMeter("mem_gb", ":.2f")
        self.tracker = MetricsTracker(
            batch_size, max(1, num_frames), max(1, num_episodes), meters, accelerator=accelerator
        )

    def set_proximal(self, mu: float) -> None:
        """FedProx's mu for the steps to come; the hooks exist only while mu > 0, so a
        FedAvg step runs no Python per parameter in backward."""
        self.mu = float(mu)
        if self.mu > 0 and not self._hooks:
            # The whole global, in memory for these steps only (lerobot-train has no such
            # term, so a FedProx site holds this one copy of the scope more).
            values = self._snapshot.tensors()
            self._hooks = [
                p.register_hook(self._proximal(p, g))
                for p, g in zip(self._scope, values, strict=True)
                if p.requires_grad
            ]
        elif self.mu == 0 and self._hooks:
            self.close()

    def _proximal(self, param: Any, global_value: Any):
        def hook(grad: Any) -> Any:
            return grad.add(param.detach() - global_value, alpha=self.mu)

        return hook

    def step(
        self, batch: dict[str, Any], grad_clip_norm: float, correction: list[Any] | None = None
    ) -> StepResult:
        """One optimizer step on a pre-processed ``batch`` (lerobot's ``update_policy``)."""
        import torch
        from lerobot.scripts.lerobot_train import update_policy

        lr = float(self.optimizer.param_groups[0]["lr"])
        self.tracker, _ = update_policy(
            self.tracker,
            self.model,
            batch,
            self.optimizer,
            grad_clip_norm,
            accelerator=self.accelerator,
            lr_scheduler=self.scheduler,
        )
        if correction is not None:  # SCAFFOLD: y <- y - lr (c - c_i), after the step
            with torch.no_grad():
                torch._foreach_add_([p.data for p in self._scope], correction, alpha=-lr)
        return StepResult(float(self.tracker.loss.val), float(self.tracker.grad_norm.val), lr)

    def close(self) -> None:
        for handle in self._hooks:
            handle.remove()
        self._hooks = []
