"""The policy side of a rollout: lerobot's observation pipeline and chunked replanning.

The observation path is lerobot-eval's (``preprocess_observation`` -> ``task`` ->
``LiberoProcessorStep`` -> the policy's pre-processor), and so is the action path (the
policy's post-processor, then the env post-processor, one action at a time). What differs:
each episode keeps its own queue of actions. ``predict_action_chunk`` is called for the
episodes whose queue is empty, batched, and the first ``replan_steps`` actions of each
chunk are executed before the next replan (paper Sec. IV-A: 10 steps, GR00T 16). Episodes
of one batch may thus be at different steps, which lets an env slot start its next
episode while others are still running.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dvla.eval.tasks import DEFAULT_REPLAN

# Called with each batch handed to the policy (after its pre-processor): lets a test see
# what reached the policy.
BatchHook = Callable[[dict[str, Any]], None]


@dataclass
class Row:
    """One running episode as the policy sees it."""

    obs: dict[str, Any]
    instruction: str
    queue: deque[np.ndarray] = field(default_factory=deque)


def stack_observations(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack per-episode observation dicts (nested, numpy) like a vector env does."""
    first = rows[0]
    out: dict[str, Any] = {}
    for key, value in first.items():
        if isinstance(value, dict):
            out[key] = stack_observations([r[key] for r in rows])
        elif value is None:
            out[key] = None
        else:
            out[key] = np.stack([np.asarray(r[key]) for r in rows])
    return out


@dataclass
class LoadedPolicy:
    policy: Any
    preprocessor: Any
    postprocessor: Any
    type: str
    path: Path


def load_pretrained(path: Path, device: str = "cpu") -> LoadedPolicy:
    """A lerobot pretrained directory (config.json, weights, processors), as saved."""
    import json

    from dvla.client.backends.lerobot_policies import (
        load_policy,
        load_policy_config,
        load_processors,
    )

    config = Path(path) / "config.json"
    if not config.is_file():
        raise FileNotFoundError(
            f"{path} is no lerobot pretrained directory (no config.json); "
            "pass a directory written by save_pretrained or "
            "decent-vla run's final_policy"
        )
    kind = json.loads(config.read_text()).get("type", "")
    pcfg = load_policy_config(str(path), policy=kind, device=device)
    if kind == "groot" and device != "cuda":
        pcfg.use_bf16 = False  # the bf16 recipe is a CUDA recipe (see build_site_policy)
    policy = load_policy(str(path), pcfg)
    policy.eval()
    pre, post = load_processors(pcfg, str(path), None)
    return LoadedPolicy(policy, pre, post, kind, Path(path))


def default_replan(kind: str) -> int:
    return DEFAULT_REPLAN.get(kind, 10)


class ChunkActor:
    """Per-episode action queues filled by batched ``predict_action_chunk`` calls."""

    def __init__(
        self,
        loaded: LoadedPolicy,
        replan_steps: int,
        image_size: int,
        on_batch: BatchHook | None = None,
    ) -> None:
        from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
        from lerobot.envs.factory import make_env_pre_post_processors

        if replan_steps < 1:
            raise ValueError(f"replan_steps is {replan_steps}; it must be >= 1")
        self.loaded, self.replan_steps, self.on_batch = loaded, replan_steps, on_batch
        env_cfg = LiberoEnvConfig(observation_height=image_size, observation_width=image_size)
        self.env_pre, self.env_post = make_env_pre_post_processors(env_cfg, loaded.policy.config)
        self.plans = 0

    def act(self, rows: Sequence[Row]) -> list[np.ndarray]:
        """The next action of each row, replanning the rows whose queue is empty."""
        empty = [r for r in rows if not r.queue]
        if empty:
            for row, actions in zip(empty, self._plan(empty), strict=True):
                row.queue.extend(actions)
        return [r.queue.popleft() for r in rows]

    def _plan(self, rows: Sequence[Row]) -> list[list[np.ndarray]]:
        import torch
        from lerobot.envs.utils import preprocess_observation
        from lerobot.utils.constants import ACTION

        batch = preprocess_observation(stack_observations([r.obs for r in rows]))
        batch["task"] = [r.instruction for r in rows]
        batch = self.loaded.preprocessor(self.env_pre(batch))
        if self.on_batch is not None:  # exactly what the policy receives
            self.on_batch(batch)
        with torch.inference_mode():
            chunk = self.loaded.policy.predict_action_chunk(batch)
        steps = min(self.replan_steps, chunk.shape[1])
        out: list[list[np.ndarray]] = [[] for _ in rows]
        for t in range(steps):
            action = self.loaded.postprocessor(chunk[:, t])
            action = self.env_post({ACTION: action})[ACTION]
            for i, a in enumerate(action.to("cpu").float().numpy()):
                out[i].append(a)
        self.plans += 1
        return out
