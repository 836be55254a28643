"""`decent-vla eval`: its flags and the scoring request they make (eval/command.py and
eval/cross_site.py carry it out)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dvla.common import exitcodes
from dvla.common.logs import configure_logging


def add_eval_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    ev = sub.add_parser("eval", help="LIBERO success rates of a policy or of a run's round")
    ev.add_argument("target", help="lerobot pretrained directory, or a run directory")
    ev.add_argument("--round", type=int, help="the run's round to score (default: latest)")
    ev.add_argument("--site", help="personalized: site-K's own model on its own tasks")
    ev.add_argument(
        "--cross-site",
        action="store_true",
        help="every site's model and the global one on every site's tasks: a K x K table "
        "(json, md, png) in RUN/eval/cross-site/round-N",
    )
    ev.add_argument(
        "--variant",
        default="base",
        choices=["base", "language", "object", "position", "task"],
        help="robustness axis (paper Table V); default: the benchmark itself",
    )
    ev.add_argument("--tasks", help="restrict, e.g. libero_spatial:0,libero_goal:3-5")
    ev.add_argument("--max-steps", type=int, help="cap each episode's steps (smoke tests)")
    ev.add_argument("--image-size", type=int, help="camera pixels (default eval.image_size)")
    ev.add_argument(
        "--episodes", type=int, help="episodes per task (default eval.n_episodes_per_task)"
    )
    ev.add_argument(
        "--replan-steps",
        type=int,
        help="actions executed per predicted chunk (default eval.replan_steps, else 10; GR00T 16)",
    )
    ev.add_argument("--n-envs", type=int, default=1, help="parallel environment processes")
    ev.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        help="default: a run's training device (backend.device); auto: CUDA when present",
    )
    ev.add_argument("--out", help="results directory (default RUN/eval/round-N[/site-K])")
    ev.add_argument("--quiet", action="store_true", help="no progress lines")


def eval_command(args: argparse.Namespace) -> int:
    """`decent-vla eval`: one policy or run round, or (--cross-site) the K x K table."""
    from dvla.eval.command import EvalRequest, run_eval
    from dvla.eval.libero_setup import LiberoUnavailable

    configure_logging("info")
    if args.cross_site:
        return _cross_site(args)
    req = EvalRequest(
        target=Path(args.target),
        round=args.round,
        site=args.site,
        variant=args.variant,
        tasks=args.tasks,
        max_steps=args.max_steps,
        image_size=args.image_size,
        n_envs=args.n_envs,
        episodes=args.episodes,
        replan_steps=args.replan_steps,
        out=Path(args.out) if args.out else None,
        device=args.device,
        quiet=args.quiet,
    )
    try:
        doc = run_eval(req)
    except LiberoUnavailable as err:
        print(f"decent-vla eval: LIBERO cannot run here: {err}", file=sys.stderr)
        return exitcodes.FAILURE
    print(
        f"success {100 * doc['success_overall']:.2f}% over {doc['num_episodes']} episodes; "
        f"results: {doc['paths']['json']}"
    )
    return exitcodes.OK


def _cross_site(args: argparse.Namespace) -> int:
    from dvla.eval.cross_site import CrossSiteRequest, run_cross_site
    from dvla.eval.libero_setup import LiberoUnavailable

    given = [f"--{k}" for k in ("site", "tasks") if getattr(args, k)]
    given += ["--variant"] if args.variant != "base" else []
    if given:
        raise ValueError(
            f"--cross-site scores every site's model on every site's own tasks; it takes "
            f"no {', '.join(given)} (valid with it: --round, --episodes, --max-steps, "
            "--image-size, --replan-steps, --n-envs, --device, --out, --quiet)"
        )
    req = CrossSiteRequest(
        run=Path(args.target),
        round=args.round,
        episodes=args.episodes,
        max_steps=args.max_steps,
        image_size=args.image_size,
        replan_steps=args.replan_steps,
        n_envs=args.n_envs,
        device=args.device,
        out=Path(args.out) if args.out else None,
        quiet=args.quiet,
    )
    try:
        doc = run_cross_site(req)
    except LiberoUnavailable as err:
        print(f"decent-vla eval: LIBERO cannot run here: {err}", file=sys.stderr)
        return exitcodes.FAILURE
    print(f"cross-site table of round {doc['round']}: {doc['paths']['markdown']}")
    return exitcodes.OK
