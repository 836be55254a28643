"""``decent-vla trial RUN``: record one operator-judged rollout, or import a file of them.

decent-vla trial RUN --site SITE --task TEXT --result pass|fail [--stage STAGE]
                     [--round N] [--operator NAME] [--setting real|sim]
                     [--perturbation-cm CM] [--note TEXT]
decent-vla trial RUN --import FILE.jsonl
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dvla.common import exitcodes
from dvla.eval.trials import (
    FINAL,
    RESULTS,
    SETTINGS,
    STAGES,
    Trial,
    TrialError,
    append_trials,
    now,
    parse_lines,
    parse_trial,
    policy_path,
    read_trials,
)

_ONE_TRIAL = ("site", "task", "result", "stage", "round", "operator", "perturbation_cm", "note")


def add_trial_parser(sub: argparse._SubParsersAction) -> None:
    tr = sub.add_parser(
        "trial",
        help="record an operator-judged rollout of a run's policy (RUN/trials/trials.jsonl)",
    )
    tr.add_argument("run", help="run directory (holds config.yaml)")
    tr.add_argument("--site", help="where the rollout ran (any id your lab uses)")
    tr.add_argument("--task", help="the instruction the policy was given")
    tr.add_argument("--result", choices=RESULTS, help="the operator's verdict")
    tr.add_argument("--stage", choices=STAGES, help="the furthest stage reached (optional)")
    tr.add_argument("--round", type=int, help="the round's policy (default: the final export)")
    tr.add_argument("--operator", help="who judged it")
    tr.add_argument("--setting", choices=SETTINGS, help="real (default) or sim")
    tr.add_argument("--perturbation-cm", type=float, help="sim: the cubes' displacement")
    tr.add_argument("--note", help="free text, one line")
    tr.add_argument(
        "--import",
        dest="import_file",
        metavar="FILE.jsonl",
        help="append the records of a JSON-lines file (the real-to-sim harness's), all or none",
    )


def _tally(trials: list[Trial], last: Trial) -> str:
    same = [
        t
        for t in trials
        if (t.run, t.round, t.site, t.task, t.setting)
        == (last.run, last.round, last.site, last.task, last.setting)
    ]
    return f"{sum(t.passed for t in same)}/{len(same)} pass"


def trial_command(args: argparse.Namespace) -> int:
    run = Path(args.run)
    if not (run / "config.yaml").is_file():
        print(f"decent-vla trial: {run} is not a run directory (no config.yaml)", file=sys.stderr)
        return exitcodes.USAGE
    try:
        if args.import_file is not None:
            return _import(run, Path(args.import_file), args)
        return _record(run, args)
    except TrialError as err:
        print(f"decent-vla trial: {err}", file=sys.stderr)
        return exitcodes.USAGE


def _import(run: Path, source: Path, args: argparse.Namespace) -> int:
    keys = (*_ONE_TRIAL, "setting")
    given = [f"--{k.replace('_', '-')}" for k in keys if getattr(args, k) is not None]
    if given:
        raise TrialError(f"--import takes no {', '.join(given)}: the file's records carry them")
    try:
        data = source.read_bytes()
    except OSError as err:
        raise TrialError(f"{source}: cannot read ({err.strerror})") from None
    trials = parse_lines(data, str(source))
    for n, t in enumerate(trials, start=1):
        if t.run != run.resolve().name:
            raise TrialError(
                f"{source}: record {n} names run {t.run!r}; this run is {run.resolve().name!r}"
            )
    path = append_trials(run, trials)
    print(f"{path}: {len(trials)} trial(s) imported from {source}")
    return exitcodes.OK


def _record(run: Path, args: argparse.Namespace) -> int:
    missing = [f"--{k}" for k in ("site", "task", "result") if getattr(args, k) is None]
    if missing:
        raise TrialError(f"needs {', '.join(missing)} (or --import FILE)")
    record = {
        "run": run.resolve().name,
        "round": FINAL if args.round is None else args.round,
        "policy": policy_path(args.round),
        "site": args.site,
        "task": args.task,
        "result": args.result,
        "setting": args.setting or "real",
        "stage": args.stage,
        "perturbation_cm": args.perturbation_cm,
        "operator": args.operator,
        "timestamp": now(),
        "note": args.note,
    }
    trial = parse_trial(record, "this trial")
    if not (run / trial.policy).is_dir():  # moved to the robot's machine: said, recorded
        print(f"decent-vla trial: note: {run / trial.policy} is not here", file=sys.stderr)
    path = append_trials(run, [trial])
    trials = read_trials(run)
    print(
        f"{path}: trial {len(trials)} recorded ({trial.site}, {trial.task!r}, {trial.result}); "
        f"this policy, site and task: {_tally(trials, trial)}"
    )
    return exitcodes.OK
