"""The LIBERO scores of a run, as `decent-vla eval` wrote them.

Layout read (eval/command.py writes it):

- ``RUN/eval/round-N/results.json``: the global model of round N (the paper's score);
- ``RUN/eval/round-N/site-K/results.json``: site K's personalized model (paper Table III);
- ``RUN/eval/round-N/robust-VARIANT/results.json``: the global model under a LIBERO-PRO
  axis (language, object, position, task; paper Table V).

Scores here are recomputed from the episodes each file lists, so pooled scores (Table
III's 8 personalized evaluations, 400 episodes) weigh every episode once. They are pooled
only when every site of the partition was scored on its own tasks: a site's model scored
on other tasks (``decent-vla eval --cross-site`` writes those to RUN/eval/cross-site/) is
no personalized success.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dvla.eval.results import EpisodeResult, success_by_suite, success_overall
from dvla.eval.tasks import SUITE_MAX_STEPS, normalize_instruction

PRO_AXES = ("language", "object", "position", "task")  # Table V, Base apart


@dataclass
class RoundScores:
    round: int
    base: list[EpisodeResult] | None = None
    sites: dict[str, list[EpisodeResult]] = field(default_factory=dict)
    variants: dict[str, list[EpisodeResult]] = field(default_factory=dict)
    # --max-steps of each evaluation (None: the suites' standard caps), keyed "" for the
    # global one, "site-K" and "robust-AXIS" for the others.
    max_steps: dict[str, int | None] = field(default_factory=dict)
    # Why the sites' results cannot be pooled (None: they can, or there are none).
    pooling_problem: str | None = None

    @property
    def success(self) -> float | None:
        return success_overall(self.base) if self.base else None

    @property
    def by_suite(self) -> dict[str, float]:
        return success_by_suite(self.base) if self.base else {}

    @property
    def merged_personalized(self) -> float | None:
        """Every site's own model on its own tasks, pooled (Table III: 8 x 50 episodes);
        None when a site is missing or was scored on tasks that are not its own."""
        if self.pooling_problem is not None:
            return None
        pooled = [e for eps in self.sites.values() for e in eps]
        return success_overall(pooled) if pooled else None

    def variant(self, axis: str) -> float | None:
        eps = self.variants.get(axis)
        return success_overall(eps) if eps else None

    @property
    def pro_overall(self) -> float | None:
        """Table V's overall: the mean of the four LIBERO-PRO axes, when all are scored."""
        scores = [self.variant(a) for a in PRO_AXES]
        if any(s is None for s in scores):
            return None
        return sum(s for s in scores if s is not None) / len(PRO_AXES)


def _episodes(path: Path) -> tuple[list[EpisodeResult], int | None]:
    doc: Any = json.loads(path.read_text())
    if not isinstance(doc, dict) or not isinstance(doc.get("episodes"), list):
        raise ValueError(f"{path}: not a results.json of `decent-vla eval`")
    cap = doc.get("max_steps")
    return [EpisodeResult(**e) for e in doc["episodes"]], cap if isinstance(cap, int) else None


def own_tasks(run_dir: Path) -> dict[str, set[str]] | None:
    """Each site's own tasks (normalized instructions) from RUN/partition.json; None
    when the run has no partition or its tasks carry no names."""
    from dvla.common.partition import PartitionManifest

    path = run_dir / "partition.json"
    if not path.is_file():
        return None
    manifest = PartitionManifest.from_json(path.read_text())
    if any(c.task_names is None for c in manifest.clients):
        return None
    return {
        c.site_id: {normalize_instruction(t) for t in c.task_names or ()} for c in manifest.clients
    }


def pooling_problem(
    sites: dict[str, list[EpisodeResult]], own: dict[str, set[str]] | None
) -> str | None:
    """Why these personalized results are no Table III score, or None when every site of
    the partition was scored on exactly its own tasks."""
    if not sites:
        return None
    if own is None:
        return "the run's partition.json names no tasks, so the sites' own tasks are unknown"
    missing = sorted(set(own) - set(sites))
    if missing:
        return f"{', '.join(missing)} of the partition not scored (no results.json)"
    for site in sorted(sites):
        if site not in own:
            return f"{site} is no site of the partition ({', '.join(sorted(own))})"
        scored = {normalize_instruction(e.instruction) for e in sites[site]}
        if scored - own[site]:
            return f"{site} was scored on {len(scored - own[site])} task(s) that are not its own"
        if own[site] - scored:
            return f"{site} was scored on {len(scored)} of its {len(own[site])} own tasks"
    return None


def _round_of(directory: Path) -> int | None:
    name = directory.name.removeprefix("round-")
    return int(name) if name.isdigit() else None


def read_scores(run_dir: Path) -> dict[int, RoundScores]:
    """Every evaluated round of a run, by round number (empty when none was evaluated)."""
    out: dict[int, RoundScores] = {}
    own = own_tasks(run_dir) if (run_dir / "eval").is_dir() else None
    for d in sorted((run_dir / "eval").glob("round-*")):
        number = _round_of(d)
        if number is None or not d.is_dir():
            continue
        rs = RoundScores(number)
        if (d / "results.json").exists():
            rs.base, rs.max_steps[""] = _episodes(d / "results.json")
        for sub in sorted(d.iterdir()):
            res = sub / "results.json"
            if not res.exists():
                continue
            if sub.name.startswith("site-"):
                rs.sites[sub.name], rs.max_steps[sub.name] = _episodes(res)
            elif sub.name.startswith("robust-"):
                axis = sub.name.removeprefix("robust-")
                rs.variants[axis], rs.max_steps[sub.name] = _episodes(res)
        rs.pooling_problem = pooling_problem(rs.sites, own)
        out[number] = rs
    return out


def best(scores: Iterable[RoundScores], key: str = "success") -> RoundScores | None:
    """The round with the highest ``key`` score; the earliest one on a tie."""
    scored = [(getattr(r, key), -r.round, r) for r in scores if getattr(r, key) is not None]
    if not scored:
        return None
    return max(scored, key=lambda t: (t[0], t[1]))[2]


def protocol_by_round(scores: dict[int, RoundScores]) -> dict[int, str]:
    """What each round's global score covers: "4 ep/task, step cap 5, partial"."""
    from dvla.eval.protocol import PAPER_EPISODES_PER_TASK, partial_reasons, protocol

    out = {}
    for n, rs in scores.items():
        p = protocol([(rs.base, rs.max_steps.get(""))]) if rs.base else None
        if p is None:
            continue
        why = partial_reasons(
            p, episodes_per_task=PAPER_EPISODES_PER_TASK, suites=list(SUITE_MAX_STEPS)
        )
        text = f"{p.episodes_cell} ep/task, step cap {p.step_cap_cell}"
        out[n] = text + (", partial" if why else "")
    return out


def successes_by_round(scores: dict[int, RoundScores]) -> dict[int, float]:
    return {n: rs.success for n, rs in scores.items() if rs.success is not None}
