"""The offline validation metric: the policy's own training loss on held-out episodes.

LIBERO rollouts cost hours on a CPU (FACTS.md, "LIBERO, offline"); the loss of
``policy.forward`` on the partition's seeded hold-out costs seconds, so every site reports
it every round and the server averages it (``val_loss`` in rounds.jsonl).

Determinism: the same weights give the same number. The frames are a fixed, evenly spaced
selection of the hold-out in index order; the flow-matching noise and time draws of
SmolVLA, pi0.5 and GR00T come from a fixed seed inside ``torch.random.fork_rng``, so the
training run's random stream is left exactly where it was.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

# Bounded cost: at most this many batches per round (the brief of issue 6: "up to 8").
MAX_VAL_BATCHES = 8
# Frames scored by the action MSE (each runs the policy's full denoising loop).
MSE_FRAMES = 4
VAL_SEED = 20_241_206


def val_indices(num_frames: int, max_frames: int) -> list[int]:
    """Evenly spaced frame indices over the hold-out, in order, at most ``max_frames``."""
    if num_frames <= 0:
        return []
    n = min(num_frames, max_frames)
    return sorted({int(i) for i in np.linspace(0, num_frames - 1, n).round()})


def _batches(dataset: Any, indices: list[int], batch_size: int) -> Iterator[dict[str, Any]]:
    from lerobot.utils.collate import lerobot_collate_fn

    for start in range(0, len(indices), batch_size):
        yield lerobot_collate_fn([dataset[i] for i in indices[start : start + batch_size]])


@contextlib.contextmanager
def _eval_mode(policy: Any, device: str) -> Iterator[None]:
    import torch

    was_training = policy.training
    devices = [torch.cuda.current_device()] if device == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(VAL_SEED)
        policy.eval()
        try:
            with torch.no_grad():
                yield
        finally:
            policy.train(was_training)


def _masked_mse(pred: Any, batch: dict[str, Any]) -> tuple[float, int]:
    """Sum of squared errors and count, over the predicted horizon and action dims."""
    import torch

    target = batch["action"]
    if target.ndim == 2:  # a policy without chunks: one action per frame
        target = target[:, None]
    horizon, dims = min(pred.shape[1], target.shape[1]), pred.shape[-1]
    err = (pred[:, :horizon].float() - target[:, :horizon, :dims].float()) ** 2
    pad = batch.get("action_is_pad")
    keep = torch.ones(err.shape[:2], dtype=torch.bool, device=err.device)
    if isinstance(pad, torch.Tensor) and pad.ndim == 2:
        keep = ~pad[:, :horizon].bool()
    err = err[keep]
    return float(err.sum()), int(err.numel())


def validation_metrics(
    policy: Any,
    preprocessor: Callable[[dict[str, Any]], dict[str, Any]],
    dataset: Any,
    *,
    batch_size: int,
    device: str = "cpu",
    autocast: Callable[[], Any] = contextlib.nullcontext,
    max_batches: int = MAX_VAL_BATCHES,
    mse_frames: int = MSE_FRAMES,
) -> dict[str, float]:
    """``val_loss`` (mean forward loss per frame) and ``val_action_mse`` on ``dataset``.

    ``val_action_mse`` compares ``predict_action_chunk`` with the ground-truth actions, both
    normalized by the pre-processor; it is left out when the policy cannot predict here.
    """
    indices = val_indices(len(dataset), max_batches * batch_size)
    if not indices:
        return {}
    total, frames = 0.0, 0
    with _eval_mode(policy, device):
        for raw in _batches(dataset, indices, batch_size):
            batch = preprocessor(raw)
            with autocast():
                loss, _ = policy.forward(batch)
            n = int(raw["action"].shape[0])
            total, frames = total + float(loss.float()) * n, frames + n
        out = {"val_loss": total / frames}
        sse, count = 0.0, 0
        for raw in _batches(dataset, indices[: max(0, mse_frames)], max(1, mse_frames)):
            batch = preprocessor(raw)
            policy.reset()  # predict_action_chunk may fill the select_action queues
            with autocast():
                pred = policy.predict_action_chunk(batch)
            s, c = _masked_mse(pred, batch)
            sse, count = sse + s, count + c
        policy.reset()
        if count:
            out["val_action_mse"] = sse / count
    return out
