"""Real-to-sim rescoring: the interface, and the writer into the trial format.

The paper rescores its three-client SO-101 checkpoints in a simulated scene (Sec. IV,
"Real-to-simulation evaluation"): Isaac Sim with RoboLab, calibrated with the real cube
positions at the moment the gripper closed in each demonstration (258 layouts, the 0 cm
control), then with the cubes shifted by up to 1, 3 and 5 cm (overlapping layouts
redrawn), each rollout scored by the furthest stage it reaches: contact (any
gripper-cube contact), transport (the cube carried in the air over the target), success
(the stack completed and holding).

**Not reachable here.** Isaac Sim and RoboLab need NVIDIA's stack and a GPU that this
project does not assume, and no scorer ships with decent-vla: nothing in this module
simulates or fakes a rollout. A lab that has the stack implements ``StageScorer`` (a
few lines around its own RoboLab task) and calls ``write_sim_trials``; the episodes land
in ``RUN/trials/trials.jsonl`` with ``setting: sim`` and their amplitude, beside the real
trials, and ``decent-vla report`` draws the stage-wise rates per amplitude. A harness on
another machine writes the JSON lines with ``sim_trial_records`` and hands the file to
``decent-vla trial RUN --import FILE.jsonl``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from dvla.eval.trials import (
    FINAL,
    STAGES,
    Trial,
    TrialError,
    append_trials,
    now,
    parse_trial,
    policy_path,
)

PAPER_AMPLITUDES_CM = (0.0, 1.0, 3.0, 5.0)  # 0 cm: the demonstrated layouts themselves


@dataclass(frozen=True)
class Layout:
    """One demonstrated scene: the task and where each cube sat (metres, the robot's
    base frame) when the gripper closed in its demonstration."""

    task: str
    cubes: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    source: str = ""  # which demonstration it was read from (dataset, episode)


@dataclass(frozen=True)
class SimEpisode:
    """One scored rollout: the layout it started from (index into the layouts) and the
    furthest stage it reached (STAGES)."""

    layout: int
    task: str
    stage: str
    note: str | None = None


class StageScorer(Protocol):
    """What a real-to-sim harness provides: roll the exported policy out from each layout,
    with its cubes shifted by up to ``amplitude_cm``, and yield one episode each.

    ``policy_dir`` is a decent-vla export (``RUN/final_policy`` or a round's), loadable
    with lerobot's ``from_pretrained``; its preprocessor carries the rename map to
    pi0.5's cameras, so the harness feeds the scene's overhead and wrist views under the
    dataset's keys (``observation.images.overhead`` / ``wrist``).
    """

    def score(
        self, policy_dir: Path, layouts: Sequence[Layout], amplitude_cm: float
    ) -> Iterable[SimEpisode]: ...


def sim_trial_records(
    run_name: str,
    episodes: Iterable[SimEpisode],
    amplitude_cm: float,
    *,
    site: str,
    round_: int | None = None,
    operator: str | None = None,
) -> list[Trial]:
    """The episodes as validated trial records (setting sim; a pass is stage success).

    ``site`` names the site the simulation was calibrated to (the paper calibrates to
    one site). An unknown stage or a negative amplitude is refused (TrialError).
    """
    out = []
    for i, ep in enumerate(episodes, start=1):
        if ep.stage not in STAGES:
            raise TrialError(f"sim episode {i}: stage {ep.stage!r}; valid: {', '.join(STAGES)}")
        record = {
            "run": run_name,
            "round": FINAL if round_ is None else round_,
            "policy": policy_path(round_),
            "site": site,
            "task": ep.task,
            "result": "pass" if ep.stage == "success" else "fail",
            "setting": "sim",
            "stage": ep.stage,
            "perturbation_cm": amplitude_cm,
            "operator": operator,
            "timestamp": now(),
            "note": f"layout {ep.layout}" + (f"; {ep.note}" if ep.note else ""),
        }
        out.append(parse_trial(record, f"sim episode {i}"))
    return out


def write_sim_trials(
    run: Path,
    scorer: StageScorer,
    layouts: Sequence[Layout],
    *,
    site: str,
    amplitudes_cm: Sequence[float] = PAPER_AMPLITUDES_CM,
    round_: int | None = None,
) -> Path:
    """Score the run's policy at every amplitude and append the episodes to its trials."""
    if not layouts:
        raise TrialError("no layouts: the paper reads one per demonstration (258)")
    run = Path(run)
    policy_dir = run / policy_path(round_)
    path = run
    for amplitude in amplitudes_cm:
        episodes = list(scorer.score(policy_dir, layouts, amplitude))
        trials = sim_trial_records(
            run.resolve().name, episodes, amplitude, site=site, round_=round_
        )
        path = append_trials(run, trials)  # each amplitude durable before the next runs
    return path
