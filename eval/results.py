"""Success rates as the paper reports them, and the files an evaluation writes.

Paper Sec. IV-A "Evaluation in simulation": 40 LIBERO tasks x 10 episodes; the score is
the success rate over all episodes (every task has the same episode count, so this is
also the mean over tasks), and each simulated result is the run's best score over the
rounds evaluated. The functions on episode lists are pure; the writers at the end turn
one evaluation into results.json, results.md and a Prometheus text file.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from dvla.common.atomic import write_bytes_atomic, write_json_atomic

RESULTS_FORMAT = "dvla.eval/v1"


@dataclass(frozen=True)
class EpisodeResult:
    suite: str
    task_id: int
    episode: int  # index of the init state (and of the seed) within the task
    success: bool
    steps: int
    seconds: float
    instruction: str  # what the policy was told (the variant's, for robustness axes)
    seed: int = 0
    variant: str = "base"

    @property
    def task_key(self) -> str:
        return f"{self.suite}:{self.task_id}"


def _rate(flags: list[bool]) -> float:
    return sum(flags) / len(flags)


def _nonempty(episodes: Iterable[EpisodeResult]) -> list[EpisodeResult]:
    eps = list(episodes)
    if not eps:
        raise ValueError("no episodes to score; an evaluation needs at least one episode")
    return eps


def success_by_task(episodes: Iterable[EpisodeResult]) -> dict[str, float]:
    """Success rate per task, keyed ``suite:task_id``, in suite then task order."""
    groups: dict[tuple[str, int], list[bool]] = defaultdict(list)
    for e in _nonempty(episodes):
        groups[(e.suite, e.task_id)].append(e.success)
    return {f"{s}:{t}": _rate(groups[(s, t)]) for s, t in sorted(groups)}


def success_by_suite(episodes: Iterable[EpisodeResult]) -> dict[str, float]:
    """Success rate per suite over its episodes."""
    groups: dict[str, list[bool]] = defaultdict(list)
    for e in _nonempty(episodes):
        groups[e.suite].append(e.success)
    return {s: _rate(groups[s]) for s in sorted(groups)}


def success_overall(episodes: Iterable[EpisodeResult]) -> float:
    """Success rate over all episodes (the paper's "averaged over the 400 episodes")."""
    return _rate([e.success for e in _nonempty(episodes)])


def best_round(scores: Mapping[int, float]) -> tuple[int, float]:
    """The evaluated round with the highest score; the earliest one on a tie."""
    if not scores:
        raise ValueError("no evaluated rounds; evaluate at least one round first")
    best = max(scores.items(), key=lambda kv: (kv[1], -kv[0]))
    return best[0], best[1]


def results_document(episodes: list[EpisodeResult], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The content of results.json: metadata, rates and every episode."""
    return {
        "format": RESULTS_FORMAT,
        **meta,
        "num_episodes": len(episodes),
        "success_overall": success_overall(episodes),
        "success_by_suite": success_by_suite(episodes),
        "success_by_task": success_by_task(episodes),
        "episodes": [asdict(e) for e in episodes],
    }


def _protocol_line(eps: list[EpisodeResult], max_steps: int | None) -> str:
    """Episodes per task, step cap and, for a partial evaluation, why: a smoke run's
    0.00 must not read like a full 400-episode one."""
    from dvla.eval.protocol import PAPER_EPISODES_PER_TASK, partial_reasons, protocol

    p = protocol([(eps, max_steps)])
    if p is None:
        return "no episodes"
    why = partial_reasons(p, episodes_per_task=PAPER_EPISODES_PER_TASK, suites=sorted(p.tasks))
    line = f"episodes per task: {p.episodes_cell}; step cap: {p.step_cap_cell}"
    return line + (f"; **partial**: {'; '.join(why)}" if why else "; full protocol")


def markdown_table(doc: Mapping[str, Any]) -> str:
    eps = [EpisodeResult(**e) for e in doc["episodes"]]
    counts: dict[str, int] = defaultdict(int)
    for e in eps:
        counts[e.suite] += 1
    where = f"round {doc['round']}" if doc.get("round") is not None else doc.get("policy", "")
    lines = [
        f"# LIBERO evaluation: {where}",
        "",
        f"variant: {doc.get('variant', 'base')}; site: {doc.get('site') or 'global'}; "
        f"replan every {doc.get('replan_steps')} steps; {doc.get('image_size')} px",
        "",
        _protocol_line(eps, doc.get("max_steps")),
        "",
        "| suite | episodes | success (%) |",
        "| --- | ---: | ---: |",
    ]
    for suite, rate in doc["success_by_suite"].items():
        lines.append(f"| {suite} | {counts[suite]} | {100 * rate:.2f} |")
    lines.append(f"| **overall** | {len(eps)} | **{100 * doc['success_overall']:.2f}** |")
    lines += ["", "| task | success (%) | instruction |", "| --- | ---: | --- |"]
    instr = {e.task_key: e.instruction for e in eps}
    for task, rate in doc["success_by_task"].items():
        lines.append(f"| {task} | {100 * rate:.1f} | {instr[task]} |")
    return "\n".join(lines) + "\n"


def prometheus_text(doc: Mapping[str, Any]) -> bytes:
    """dvla_eval_success_rate{suite,variant}, one registry per call (nothing global)."""
    from prometheus_client import CollectorRegistry, Gauge, generate_latest

    registry = CollectorRegistry()
    rate = Gauge(
        "dvla_eval_success_rate",
        "LIBERO success rate (0-1) of the last evaluation",
        ["suite", "variant"],
        registry=registry,
    )
    episodes = Gauge(
        "dvla_eval_episodes",
        "episodes scored by the last evaluation",
        ["suite", "variant"],
        registry=registry,
    )
    variant = str(doc.get("variant", "base"))
    counts: dict[str, int] = defaultdict(int)
    for e in doc["episodes"]:
        counts[e["suite"]] += 1
    for suite, value in doc["success_by_suite"].items():
        rate.labels(suite=suite, variant=variant).set(value)
        episodes.labels(suite=suite, variant=variant).set(counts[suite])
    rate.labels(suite="all", variant=variant).set(doc["success_overall"])
    episodes.labels(suite="all", variant=variant).set(len(doc["episodes"]))
    if doc.get("round") is not None:
        Gauge("dvla_eval_round", "round of the checkpoint evaluated", registry=registry).set(
            doc["round"]
        )
    return generate_latest(registry)


def write_results(out_dir: Path, doc: Mapping[str, Any]) -> dict[str, Path]:
    """results.json, results.md and metrics.prom in ``out_dir``."""
    paths = {
        "json": out_dir / "results.json",
        "markdown": out_dir / "results.md",
        "prometheus": out_dir / "metrics.prom",
    }
    write_json_atomic(paths["json"], doc)
    write_bytes_atomic(paths["markdown"], markdown_table(doc).encode())
    write_bytes_atomic(paths["prometheus"], prometheus_text(doc))
    return paths


def best_over_rounds(eval_dir: Path, variant: str = "base") -> dict[str, Any] | None:
    """Best global score over RUN/eval/round-*/results.json (the paper's reported score)."""
    scores: dict[int, float] = {}
    for path in sorted(eval_dir.glob("round-*/results.json")):
        doc = json.loads(path.read_text())
        if doc.get("variant", "base") == variant and not doc.get("site"):
            scores[int(doc["round"])] = float(doc["success_overall"])
    if not scores:
        return None
    round_, score = best_round(scores)
    summary = {
        "variant": variant,
        "best_round": round_,
        "best_success": score,
        "rounds": {str(r): s for r, s in sorted(scores.items())},
    }
    write_json_atomic(eval_dir / "best.json", summary)
    return summary
