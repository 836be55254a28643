"""How long a LIBERO evaluation takes here, with the evaluator's own code and settings.

    python bench/eval_speed.py [--policy PRETRAINED] [--image-size 256] [--steps 20]
                               [--n-envs 1 2]

Measures, on libero_spatial task 0: the first and a later reset of a simulator, seconds
per env step (physics + rendering at --image-size), seconds per policy call (one chunk),
and for each --n-envs the wall time of a short batch of episodes through the real
event loop (rollout.run_episodes). Projects a full paper evaluation (40 tasks x 10
episodes, every episode at its suite's step cap: an upper bound, since a success ends an
episode early). Without --policy a tiny SmolVLA is built offline (the policy cost of a
full-size model is not measured here). Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

# Paper Sec. IV-A: 40 tasks x 10 episodes; per-suite caps of lerobot's LIBERO env.
TASKS_PER_SUITE = 10
EPISODES_PER_TASK = 10


def _tiny_policy(tmp: Path) -> Path:
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    data = make_synthetic_libero(
        tmp / "data", num_tasks=4, episodes_per_task=2, frames_per_episode=12
    )
    return build_tiny_policy("smolvla", tmp / "smolvla", data)


def _time_env(image_size: int, steps: int) -> dict[str, float]:
    from dvla.eval.envs import LiberoSimulator
    from dvla.eval.tasks import episode_specs

    specs = episode_specs({"libero_spatial": {0}}, 2, steps)
    sim = LiberoSimulator(image_size)
    try:
        t = time.perf_counter()
        sim.open(specs[0])
        first = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(steps):
            sim.step(np.zeros(7, np.float32))
        step = (time.perf_counter() - t) / steps
        t = time.perf_counter()
        sim.open(specs[1])
        later = time.perf_counter() - t
    finally:
        sim.close()
    return {"first_reset_s": first, "reset_s": later, "step_s": step}


def _time_episodes(actor, image_size: int, steps: int, n_envs: int) -> float:  # type: ignore[no-untyped-def]
    """Steady-state wall seconds per episode: the first wave (first resets) is left out."""
    from dvla.eval.rollout import evaluate
    from dvla.eval.tasks import episode_specs

    specs = episode_specs({"libero_spatial": {0}}, 3 * n_envs, steps)
    done: list[float] = []
    evaluate(
        specs, actor, n_envs, image_size, on_episode=lambda _r: done.append(time.perf_counter())
    )
    return (done[-1] - done[n_envs - 1]) / (len(done) - n_envs)


def main() -> None:
    import torch

    from dvla.common.logs import configure_logging
    from dvla.eval.actor import ChunkActor, load_pretrained
    from dvla.eval.libero_setup import prepare_libero
    from dvla.eval.tasks import SUITE_MAX_STEPS

    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--policy", help="lerobot pretrained directory (default: tiny SmolVLA)")
    p.add_argument("--image-size", type=int, default=256)
    p.add_argument("--steps", type=int, default=20, help="env steps per measured episode")
    p.add_argument("--replan-steps", type=int, default=10)
    p.add_argument("--n-envs", type=int, nargs="+", default=[1, 2])
    args = p.parse_args()
    configure_logging("warning")  # the per-episode events would drown the figures
    torch.set_num_threads(1)
    prepare_libero()
    with tempfile.TemporaryDirectory() as tmp:
        policy = Path(args.policy) if args.policy else _tiny_policy(Path(tmp))
        actor = ChunkActor(load_pretrained(policy), args.replan_steps, args.image_size)
        env = _time_env(args.image_size, args.steps)
        print(
            f"image {args.image_size} px, policy {policy.name}, replan every "
            f"{args.replan_steps} steps"
        )
        print(
            f"  first reset {env['first_reset_s']:.1f} s, later reset {env['reset_s']:.1f} s,"
            f" env step {env['step_s']:.3f} s"
        )
        per_episode = {
            n: _time_episodes(actor, args.image_size, args.steps, n) for n in args.n_envs
        }
    mean_cap = sum(SUITE_MAX_STEPS.values()) / len(SUITE_MAX_STEPS)
    total = len(SUITE_MAX_STEPS) * TASKS_PER_SUITE * EPISODES_PER_TASK
    base = per_episode[args.n_envs[0]]
    for n, s in per_episode.items():
        # n slots finish an episode every s seconds: one slot takes n * s per episode, of
        # which the reset is one part; the rest scales with the steps (policy included).
        step_cost = max(n * s - env["reset_s"], 1e-9) / args.steps
        full_episode = env["reset_s"] + mean_cap * step_cost
        print(
            f"  n_envs {n}: {s:.1f} s wall per {args.steps}-step episode, "
            f"{step_cost:.3f} s per step per slot (policy included), "
            f"x{base / s:.2f} throughput vs n_envs {args.n_envs[0]}; a "
            f"{mean_cap:.0f}-step episode {full_episode:.0f} s; projected {total} "
            f"episodes: {total * full_episode / n / 3600:.1f} h"
        )


if __name__ == "__main__":
    main()
