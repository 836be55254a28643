"""Evaluation-only experiments (``eval.only``): a checkpoint scored as it is.

Paper Table I's pi0.5 centralized row is the released LIBERO checkpoint scored at 50
episodes per task, not a model trained here: `decent-vla run` of such a file federates
nothing and evaluates ``backend.pretrained`` with the experiment's benchmark, episodes
and device. Its results are the run's round 0 (RUN/eval/round-0/), which `decent-vla
report` and its paper tables read like any evaluated round.
"""

from __future__ import annotations

from pathlib import Path

from dvla.common import exitcodes
from dvla.common.atomic import write_json_atomic
from dvla.common.config import ExperimentConfig, LerobotBackendConfig


def describe(exp: ExperimentConfig) -> str:
    """What `decent-vla run --dry-run` prints for an evaluation-only experiment."""
    b, e = exp.backend, exp.eval
    suites = ", ".join(e.benchmark.suites) if e.benchmark else "every LIBERO suite"
    return (
        f"evaluation only (eval.only): {getattr(b, 'pretrained', b.name)} scored as it is, "
        f"no federation; tasks {e.tasks or suites}, {e.n_episodes_per_task} episodes per "
        "task; results in RUN/eval/round-0"
    )


def evaluate_only(exp: ExperimentConfig, out: Path) -> int:
    """An evaluation-only experiment: backend.pretrained scored as it is, no federation;
    the results are the run's round 0 (RUN/eval/round-0/), which `decent-vla report`
    and its paper tables read like any evaluated round."""
    from dvla.eval.command import EvalRequest, run_eval

    b = exp.backend
    if not isinstance(b, LerobotBackendConfig):
        raise ValueError("eval.only needs a lerobot backend: it scores backend.pretrained")
    suites = exp.eval.benchmark.suites if exp.eval.benchmark else None
    target = Path(b.pretrained)
    if not target.exists():  # a hub id (lerobot/pi05_libero): the evaluator reads files
        from huggingface_hub import snapshot_download

        target = Path(snapshot_download(b.pretrained))
    doc = run_eval(
        EvalRequest(
            target=target,
            tasks=exp.eval.tasks or (",".join(suites) if suites else None),
            max_steps=exp.eval.max_steps,
            episodes=exp.eval.n_episodes_per_task,
            out=out / "eval" / "round-0",
            device=b.device,
        )
    )
    write_json_atomic(
        out / "summary.json",
        {"experiment": exp.name, "evaluation_only": True, "success": doc["success_overall"]},
    )
    print(f"success {100 * doc['success_overall']:.2f}% over {doc['num_episodes']} episodes")
    print(f"results in {out / 'eval' / 'round-0'}")
    return exitcodes.OK
