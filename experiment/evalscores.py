"""The LIBERO scores of a run, as `decent-vla eval` wrote them.

Layout read (eval/command.py writes it):

- ``RUN/eval/round-N/results.json``: the global model of round N (the paper's score);
- ``RUN/eval/round-N/site-K/results.json``: site K's personalized model (paper Table III);
- ``RUN/eval/round-N/robust-VARIANT/results.json``: the global model under a LIBERO-PRO
  axis (language, object, position, task; paper Table V).

Scores here are recomputed from the episodes each file lists, so pooled scores (Table
III's 8 personalized evaluations, 400 episodes) weigh every episode once.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dvla.eval.results import EpisodeResult, success_by_suite, success_overall

PRO_AXES = ("language", "object", "position", "task")  # Table V, Base apart


@dataclass
class RoundScores:
    round: int
    base: list[EpisodeResult] | None = None
    sites: dict[str, list[EpisodeResult]] = field(default_factory=dict)
    variants: dict[str, list[EpisodeResult]] = field(default_factory=dict)

    @property
    def success(self) -> float | None:
        return success_overall(self.base) if self.base else None

    @property
    def by_suite(self) -> dict[str, float]:
        return success_by_suite(self.base) if self.base else {}

    @property
    def merged_personalized(self) -> float | None:
        """Every site's own model on its own tasks, pooled (Table III: 8 x 50 episodes)."""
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


def _episodes(path: Path) -> list[EpisodeResult]:
    doc: Any = json.loads(path.read_text())
    if not isinstance(doc, dict) or not isinstance(doc.get("episodes"), list):
        raise ValueError(f"{path}: not a results.json of `decent-vla eval`")
    return [EpisodeResult(**e) for e in doc["episodes"]]


def _round_of(directory: Path) -> int | None:
    name = directory.name.removeprefix("round-")
    return int(name) if name.isdigit() else None


def read_scores(run_dir: Path) -> dict[int, RoundScores]:
    """Every evaluated round of a run, by round number (empty when none was evaluated)."""
    out: dict[int, RoundScores] = {}
    for d in sorted((run_dir / "eval").glob("round-*")):
        number = _round_of(d)
        if number is None or not d.is_dir():
            continue
        rs = RoundScores(number)
        if (d / "results.json").exists():
            rs.base = _episodes(d / "results.json")
        for sub in sorted(d.iterdir()):
            res = sub / "results.json"
            if not res.exists():
                continue
            if sub.name.startswith("site-"):
                rs.sites[sub.name] = _episodes(res)
            elif sub.name.startswith("robust-"):
                rs.variants[sub.name.removeprefix("robust-")] = _episodes(res)
        out[number] = rs
    return out


def best(scores: Iterable[RoundScores], key: str = "success") -> RoundScores | None:
    """The round with the highest ``key`` score; the earliest one on a tie."""
    scored = [(getattr(r, key), -r.round, r) for r in scores if getattr(r, key) is not None]
    if not scored:
        return None
    return max(scored, key=lambda t: (t[0], t[1]))[2]


def successes_by_round(scores: dict[int, RoundScores]) -> dict[int, float]:
    return {n: rs.success for n, rs in scores.items() if rs.success is not None}
