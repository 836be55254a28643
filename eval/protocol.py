"""How much of the paper's evaluation protocol a score covers, and why it is partial.

Paper Sec. IV-A: every one of the 40 LIBERO tasks (4 suites x 10) is scored over 10
episodes with each suite's standard step cap (eval/tasks.py ``SUITE_MAX_STEPS``); the
released pi0.5 checkpoint's row of Table I is rescored at 50 episodes per task. A 4-episode,
5-step smoke evaluation otherwise prints the same "0.00" as a full one, so every table
that shows a score shows its protocol beside it and marks a partial one.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from dvla.eval.results import EpisodeResult
from dvla.eval.tasks import SUITE_MAX_STEPS

# Paper Sec. IV-A: "40 tasks in LIBERO with 10 trials each".
PAPER_EPISODES_PER_TASK = 10
# Paper Sec. IV-B: the released pi0.5 LIBERO checkpoint "rescored ... at 50 episodes per task".
RELEASED_CHECKPOINT_EPISODES_PER_TASK = 50
# Each of the four LIBERO suites of the paper has 10 tasks.
SUITE_NUM_TASKS = 10


@dataclass(frozen=True)
class Protocol:
    """What one score was computed from."""

    episodes_per_task: tuple[int, int]  # fewest, most over the tasks scored
    step_caps: frozenset[int | None]  # the evaluations' --max-steps (None: suite standard)
    tasks: dict[str, int]  # suite -> tasks scored

    @property
    def episodes_cell(self) -> str:
        lo, hi = self.episodes_per_task
        return str(lo) if lo == hi else f"{lo}-{hi}"

    @property
    def step_cap_cell(self) -> str:
        caps = sorted(("standard" if c is None else str(c)) for c in self.step_caps)
        return "/".join(caps) if caps else "-"


def protocol(parts: Iterable[tuple[Sequence[EpisodeResult], int | None]]) -> Protocol | None:
    """The protocol of a score over ``(episodes, max_steps)`` evaluations. An episode is
    counted once however many scores of a row it feeds; each variant (LIBERO-PRO axis)
    counts apart, and a suite's task count is the smallest over the variants."""
    seen: dict[tuple[str, str, int], set[int]] = defaultdict(set)
    caps: set[int | None] = set()
    for episodes, cap in parts:
        if not episodes:
            continue
        caps.add(cap)
        for e in episodes:
            seen[(e.variant, e.suite, e.task_id)].add(e.episode)
    if not seen:
        return None
    by_variant: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for variant, suite, _ in seen:
        by_variant[variant][suite] += 1
    suites = {s for counts in by_variant.values() for s in counts}
    tasks = {s: min(counts.get(s, 0) for counts in by_variant.values()) for s in sorted(suites)}
    counts = [len(eps) for eps in seen.values()]
    return Protocol((min(counts), max(counts)), frozenset(caps), tasks)


def partial_reasons(
    p: Protocol, *, episodes_per_task: int, suites: Sequence[str] | None
) -> list[str]:
    """Why ``p`` falls short of the protocol: fewer episodes per task than
    ``episodes_per_task``, fewer tasks than every suite of ``suites`` holds (None: the
    task set is checked elsewhere, e.g. a site's own tasks), or a step cap below a suite's
    standard one. Empty: a full evaluation."""
    reasons = []
    if p.episodes_per_task[0] < episodes_per_task:
        reasons.append(f"{p.episodes_cell} episodes per task < {episodes_per_task}")
    for s in suites or ():
        if p.tasks.get(s, 0) < SUITE_NUM_TASKS:
            reasons.append(f"{s} {p.tasks.get(s, 0)}/{SUITE_NUM_TASKS} tasks")
    caps = sorted(c for c in p.step_caps if c is not None)
    for s in sorted(p.tasks):
        if caps and s in SUITE_MAX_STEPS and caps[0] < SUITE_MAX_STEPS[s]:
            reasons.append(f"{s} step cap {caps[0]} < {SUITE_MAX_STEPS[s]}")
    return reasons
