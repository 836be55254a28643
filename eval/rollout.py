"""Run a list of LIBERO episodes over a set of env slots with one policy.

An event loop: every slot runs one episode at a time; when replies arrive, finished
episodes are scored and the slot takes the next pending episode, and the episodes that
go on get their next action from the actor (one batched policy call for all that need a
new chunk). A slow reset in one slot never stalls the others.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import IO, Any

import structlog

from dvla.eval.actor import ChunkActor, Row
from dvla.eval.envs import Slot, make_slots, ready_slots
from dvla.eval.results import EpisodeResult
from dvla.eval.tasks import EpisodeSpec

log = structlog.get_logger("dvla.eval")

EpisodeHook = Callable[[EpisodeResult], None]


@dataclass
class _Running:
    spec: EpisodeSpec
    row: Row | None
    steps: int
    t0: float
    success: bool = False


class ProgressLine:
    """episodes done / total and the running success rate, on one terminal line."""

    def __init__(self, total: int, stream: IO[str] | None = None) -> None:
        self.total, self.done, self.successes = total, 0, 0
        self.stream = stream or sys.stderr
        self.t0 = time.monotonic()

    def update(self, r: EpisodeResult) -> None:
        self.done += 1
        self.successes += int(r.success)
        elapsed = time.monotonic() - self.t0
        eta = elapsed / self.done * (self.total - self.done)
        self.stream.write(
            f"eval {self.done}/{self.total} episodes | success {self.successes}/{self.done} "
            f"({100 * self.successes / self.done:.1f}%) | {r.task_key} ep {r.episode}: "
            f"{'success' if r.success else 'fail'} in {r.steps} steps ({r.seconds:.1f} s) | "
            f"elapsed {elapsed:.0f} s, eta {eta:.0f} s\n"
        )
        self.stream.flush()


def _finish(run: _Running, hook: EpisodeHook | None) -> EpisodeResult:
    result = EpisodeResult(
        suite=run.spec.suite,
        task_id=run.spec.task_id,
        episode=run.spec.episode,
        success=run.success,
        steps=run.steps,
        seconds=round(time.monotonic() - run.t0, 3),
        instruction=run.spec.instruction,
        seed=run.spec.seed,
        variant=run.spec.variant,
    )
    log.info(
        "eval.episode",
        suite=result.suite,
        task_id=result.task_id,
        episode=result.episode,
        success=result.success,
        steps=result.steps,
        seconds=result.seconds,
        variant=result.variant,
    )
    if hook is not None:
        hook(result)
    return result


def _absorb(run: _Running, reply: dict[str, Any]) -> bool:
    """Take a slot's reply into the episode; True when the episode is over."""
    if run.row is None:  # the reply to "open"
        run.row = Row(obs=reply["obs"], instruction=run.spec.instruction)
        return False
    run.steps += 1
    run.row.obs = reply["obs"]
    run.success = reply["success"]
    return run.success or reply.get("terminated", False) or run.steps >= run.spec.max_steps


def run_episodes(
    specs: Sequence[EpisodeSpec],
    actor: ChunkActor,
    slots: Sequence[Slot],
    on_episode: EpisodeHook | None = None,
) -> list[EpisodeResult]:
    """Every episode of ``specs``, in their order of completion."""
    pending = deque(specs)
    running: dict[int, _Running] = {}
    results: list[EpisodeResult] = []

    def start(i: int) -> None:
        spec = pending.popleft()
        running[i] = _Running(spec, None, 0, time.monotonic())
        slots[i].submit("open", spec)

    for i in range(min(len(slots), len(pending))):
        start(i)
    while running:
        going = []
        for i in ready_slots({i: slots[i] for i in running}):
            run = running[i]
            if _absorb(run, slots[i].result()):
                results.append(_finish(run, on_episode))
                del running[i]
                if pending:
                    start(i)
            else:
                going.append(i)
        if going:
            actions = actor.act([running[i].row for i in going])  # type: ignore[misc]
            for i, action in zip(going, actions, strict=True):
                slots[i].submit("step", action)
    return results


def evaluate(
    specs: Sequence[EpisodeSpec],
    actor: ChunkActor,
    n_envs: int,
    image_size: int,
    on_episode: EpisodeHook | None = None,
) -> list[EpisodeResult]:
    """Start ``n_envs`` slots, run ``specs``, close the slots (also on failure)."""
    slots = make_slots(min(n_envs, max(1, len(specs))), image_size)
    try:
        actor.loaded.policy.reset()
        return run_episodes(specs, actor, slots, on_episode)
    finally:
        for s in slots:
            s.close()
