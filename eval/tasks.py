"""Which LIBERO episodes an evaluation runs: suites, tasks, init states and seeds.

Episode ``e`` of a task starts from the task's ``e``-th fixed init state (LIBERO's
``init_files``, 50 per task) with seed ``SEED_BASE + e``: what ``lerobot-eval`` does with
its default seed and one environment per task, so the two harnesses see the same starts.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from dvla.common.config import LIBERO_SUITES

# lerobot-eval's default ``seed``.
SEED_BASE = 1000
# lerobot.envs.libero.TASK_SUITE_MAX_STEPS (longest training demo plus a margin), copied
# so that planning an evaluation needs no simulator import.
SUITE_MAX_STEPS = {
    "libero_spatial": 280,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
}
# Paper Sec. IV-A: SmolVLA and pi0.5 execute 10-step chunks between replans, GR00T 16.
DEFAULT_REPLAN = {"smolvla": 10, "pi05": 10, "groot": 16}

_LANGUAGE = re.compile(r"\(:language\s+([^)]*)\)")


@dataclass(frozen=True)
class EpisodeSpec:
    suite: str
    task_id: int
    episode: int  # init-state index
    seed: int
    instruction: str  # the language the policy receives
    max_steps: int
    bddl_file: str | None = None  # the task file (None: the suite's own)
    init_states_file: str | None = None  # None: the suite's own init states
    variant: str = "base"

    @property
    def env_key(self) -> tuple[str, int, str | None, str | None]:
        """Episodes with one key share one simulator instance in a worker."""
        return (self.suite, self.task_id, self.bddl_file, self.init_states_file)


def parse_task_filter(text: str | None, suites: Sequence[str]) -> dict[str, set[int] | None]:
    """``SUITE[:ID[-ID]]`` items, comma-separated (``libero_spatial:0,libero_goal:3-5``).

    Returns suite -> task ids (None: every task of the suite). Without a filter: ``suites``.
    """
    if not text:
        return {s: None for s in suites}
    out: dict[str, set[int] | None] = {}
    for item in (x.strip() for x in text.split(",") if x.strip()):
        suite, _, ids = item.partition(":")
        if suite not in LIBERO_SUITES:
            raise ValueError(
                f"--tasks: unknown suite {suite!r} in {item!r}; valid suites: "
                f"{', '.join(LIBERO_SUITES)}"
            )
        if not ids:
            out[suite] = None
            continue
        lo, _, hi = ids.partition("-")
        if not lo.isdigit() or (hi and not hi.isdigit()):
            raise ValueError(
                f"--tasks: {item!r} is not SUITE, SUITE:ID or SUITE:FIRST-LAST with task ids 0-9"
            )
        if suite in out and out[suite] is None:
            continue  # the whole suite is already chosen
        out[suite] = (out.get(suite) or set()) | set(range(int(lo), int(hi or lo) + 1))
    return out


def bddl_language(path: str | Path) -> str:
    """The instruction a task file states (its ``(:language ...)``)."""
    text = Path(path).read_text()
    match = _LANGUAGE.search(text)
    if match is None:
        raise ValueError(f"{path} has no (:language ...) clause; is it a LIBERO task file?")
    return " ".join(match.group(1).split())


def normalize_instruction(text: str) -> str:
    return " ".join(text.lower().replace(".", " ").split())


def suite_tasks(suite: str) -> list[tuple[int, str, str]]:
    """(task id, instruction, bddl path) of a suite; needs ``prepare_libero`` first."""
    from lerobot.envs.libero import _get_suite
    from libero.libero import get_libero_path

    bench = _get_suite(suite)
    root = Path(get_libero_path("bddl_files"))
    return [
        (i, t.language, str(root / t.problem_folder / t.bddl_file))
        for i, t in enumerate(bench.tasks)
    ]


def episode_specs(
    selection: dict[str, set[int] | None], n_episodes: int, max_steps: int | None = None
) -> list[EpisodeSpec]:
    """The base episodes of ``selection``: n_episodes per task, task by task."""
    specs = []
    for suite, ids in selection.items():
        tasks = suite_tasks(suite)
        unknown = sorted(set(ids or ()) - {t[0] for t in tasks})
        if unknown:
            raise ValueError(f"--tasks: {suite} has tasks 0-{len(tasks) - 1}; got {unknown}")
        steps = min(SUITE_MAX_STEPS[suite], max_steps or SUITE_MAX_STEPS[suite])
        for task_id, language, bddl in tasks:
            if ids is not None and task_id not in ids:
                continue
            specs += [
                EpisodeSpec(suite, task_id, e, SEED_BASE + e, language, steps, bddl)
                for e in range(n_episodes)
            ]
    return specs


def selection_for_instructions(
    instructions: Iterable[str], suites: Sequence[str]
) -> dict[str, set[int] | None]:
    """The LIBERO tasks whose instructions are ``instructions`` (a site's own tasks)."""
    index = {
        normalize_instruction(lang): (suite, tid)
        for suite in suites
        for tid, lang, _ in suite_tasks(suite)
    }
    out: dict[str, set[int]] = {}
    for text in instructions:
        hit = index.get(normalize_instruction(text))
        if hit is None:
            raise ValueError(
                f"the site's task {text!r} is no LIBERO task of "
                f"{', '.join(suites)}; personalized evaluation needs a dataset "
                "whose task strings are LIBERO instructions"
            )
        out.setdefault(hit[0], set()).add(hit[1])
    return dict(out)


def with_variant(spec: EpisodeSpec, variant: str, **changes: object) -> EpisodeSpec:
    return replace(spec, variant=variant, **changes)  # type: ignore[arg-type]
