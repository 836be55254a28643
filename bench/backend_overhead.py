"""The lerobot backend's overhead: K local steps through the backend vs plain lerobot.

    python bench/backend_overhead.py [--policy smolvla pi05 groot] [--steps 40] [--reps 4]

Both sides train the same tiny real policy on the same synthetic LIBERO-like shard with
the policy's optimizer preset, batch 4, one torch thread; the plain side is lerobot's own
API only (from_pretrained, make_pre_post_processors, LeRobotDataset, a DataLoader, the
preset optimizer). Runs alternate and medians are compared. Prints figures, asserts
nothing.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def plain_lerobot(pretrained: Path, dataset: Path, steps: int, batch: int):  # type: ignore[no-untyped-def]
    """A plain lerobot fine-tuning loop; returns a function that runs ``steps`` steps."""
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from dvla.client.backends.lerobot_sidecar import build_context

    with build_context(pretrained):
        cfg = PreTrainedConfig.from_pretrained(str(pretrained))
        cfg.device = "cpu"
        policy = get_policy_class(cfg.type).from_pretrained(str(pretrained), config=cfg)
    meta = LeRobotDatasetMetadata("dvla/synthetic-libero", root=dataset)
    pre, _ = make_pre_post_processors(
        cfg, pretrained_path=str(pretrained), dataset_stats=meta.stats
    )
    ds = LeRobotDataset(
        "dvla/synthetic-libero", root=dataset, delta_timestamps=resolve_delta_timestamps(cfg, meta)
    )
    loader = torch.utils.data.DataLoader(
        ds, batch_size=batch, shuffle=True, drop_last=True, num_workers=0
    )
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    clip = cfg.get_optimizer_preset().grad_clip_norm
    policy.train()

    def run() -> float:
        t0 = time.perf_counter()
        it = iter(loader)
        for _ in range(steps):
            try:
                b = next(it)
            except StopIteration:
                it = iter(loader)
                b = next(it)
            loss, _ = policy.forward(pre(b))
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
            opt.step()
            opt.zero_grad(set_to_none=True)
        return time.perf_counter() - t0

    return run


def via_backend(pretrained: Path, dataset: Path, steps: int, batch: int, state: Path):  # type: ignore[no-untyped-def]
    from dvla.client.backend import TrainPlan
    from dvla.client.backends import SiteData, build_backend
    from dvla.common.config import parse_config

    policy = __import__("json").loads((pretrained / "config.json").read_text())["type"]
    exp = parse_config(
        {
            "name": "bench",
            "backend": {
                "name": "lerobot",
                "policy": policy,
                "pretrained": str(pretrained),
                "device": "cpu",
                "batch_size": batch,
            },
            "data": {"repo_id": str(dataset)},
            "fl": {"rounds": 100, "local_steps": steps},
        }
    )
    backend = build_backend(exp, site_id="site-0", data=SiteData(None), state_dir=state)
    rounds = iter(range(1, 10**6))

    def run() -> float:
        t0 = time.perf_counter()
        backend.set_scope(backend.get_scope())  # what the daemon does each round
        backend.train(TrainPlan(next(rounds), steps))
        return time.perf_counter() - t0

    return run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", nargs="+", default=["smolvla", "pi05", "groot"])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--reps", type=int, default=4)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    print(
        f"{'policy':<8} {'plain s':>8} {'backend s':>9} {'overhead':>9}  "
        f"({a.steps} steps, batch 4, median of {a.reps})"
    )
    with tempfile.TemporaryDirectory(prefix="dvla-bench-") as d:
        data = make_synthetic_libero(Path(d) / "data")
        for policy in a.policy:
            pretrained = build_tiny_policy(policy, Path(d) / policy, data)
            plain = plain_lerobot(pretrained, data, a.steps, 4)
            ours = via_backend(pretrained, data, a.steps, 4, Path(d) / f"{policy}-state")
            plain()
            ours()  # warm-up: first-batch decoding, allocator
            tp, tb = [], []
            for _ in range(a.reps):
                tp.append(plain())
                tb.append(ours())
            p, b = statistics.median(tp), statistics.median(tb)
            print(f"{policy:<8} {p:>8.2f} {b:>9.2f} {100 * (b - p) / p:>+8.1f}%", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
