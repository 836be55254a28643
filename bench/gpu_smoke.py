"""`make gpu-smoke`: one loopback round of each policy stand-in on CUDA (issue 14, item 8).

    python bench/gpu_smoke.py [--steps 5] [--policies smolvla pi05 groot]

On a machine with CUDA: for SmolVLA, pi0.5 and GR00T N1.7 it builds the stand-in of the
public base checkpoint (tests/standins.py: the real feature names, dims and
normalization, tiny sizes) and a LIBERO-named dataset, then runs `decent-vla run` of the
policy's paper FedAvg config (its scope, rename map and empty cameras) with one
dvla-server and two dvla-clients on this GPU, one round of ``--steps`` local steps, under
the recipe's bf16 autocast (the site logs whether it is on). Printed per policy: the
sites' step time, peak GPU memory (torch.cuda.max_memory_allocated at each site) and the
round time. Without CUDA it says so and exits 0: nothing here is a CPU figure.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

POLICIES = ("smolvla", "pi05", "groot")


def cuda_or_reason() -> str | None:
    """None when a CUDA device can run the smoke, else why not."""
    try:
        import torch
    except ImportError as err:
        return f"torch is not installed ({err})"
    if not torch.cuda.is_available():
        build = torch.version.cuda or "a CPU-only build"
        return f"no CUDA device is visible to torch {torch.__version__} (CUDA {build})"
    return None


def _train_events(run_dir: Path) -> list[dict]:  # type: ignore[type-arg]
    from dvla.common.logs import read_json_events

    events = []
    for log in sorted((run_dir / "logs").glob("site-*.log")):
        events += [e for e in read_json_events(log) if e.get("event") == "train.done"]
    return events


def smoke(policy: str, work: Path, steps: int, device: str = "cuda") -> dict[str, float]:
    from dvla.client.dataset import make_synthetic_libero
    from dvla.common.config import load_config
    from dvla.tiny.parts import dataset_meta
    from dvla.tiny.parts import task_strings as _task_strings
    from tests import standins
    from tests.procs import run_tiny_federation

    data = make_synthetic_libero(work / "data", num_tasks=4, episodes_per_task=2)
    tasks = _task_strings(dataset_meta(data))
    build = {
        "smolvla": standins.build_smolvla_base,
        "pi05": standins.build_pi05_base,
        "groot": standins.build_groot_n17_raw,
    }[policy]
    pretrained = build(work / f"{policy}-base", tasks)
    b = load_config(ROOT / "configs" / "paper" / f"{policy}_libero_fedavg.yaml").backend
    extra = {
        "device": device,
        "rename_map": dict(getattr(b, "rename_map", {}) or {}),
        "empty_cameras": getattr(b, "empty_cameras", 0),
        "outside_scope": getattr(b, "outside_scope", "frozen"),
    }
    scope = getattr(b, "scope", "full")
    run = run_tiny_federation(pretrained, data, work, policy, scope, extra, 1, steps)
    events = _train_events(run)
    rows = [json.loads(x) for x in (run / "server" / "rounds.jsonl").read_text().splitlines()]
    steps_per_s = [float(e["steps_per_s"]) for e in events]
    return {
        "step_s": 1.0 / (sum(steps_per_s) / len(steps_per_s)),
        "gpu_peak_mib": max(float(e.get("gpu_peak_mem_bytes", 0.0)) for e in events) / 2**20,
        "round_s": sum(r["duration_s"] for r in rows) / len(rows),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES))
    p.add_argument(
        "--cpu-plumbing",
        action="store_true",
        help="run it on the CPU anyway: checks the plumbing, the figures mean nothing",
    )
    args = p.parse_args(argv)
    why = None if args.cpu_plumbing else cuda_or_reason()
    if why is not None:
        print(f"gpu-smoke: skipped: {why}; run it on a machine with a CUDA GPU")
        return 0
    from dvla.common.logs import configure_logging

    configure_logging("warning")  # the libraries' bars and prints go to the log, not here
    print("| policy | step (s) | peak GPU memory per site (MiB) | round (s) |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="dvla-gpu-smoke-") as d:
        for policy in args.policies:
            r = smoke(policy, Path(d) / policy, args.steps, "cpu" if args.cpu_plumbing else "cuda")
            print(
                f"| {policy} | {r['step_s']:.3f} | {r['gpu_peak_mib']:.0f} | {r['round_s']:.1f} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
