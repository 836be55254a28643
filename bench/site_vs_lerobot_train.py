"""A site's local steps against lerobot-train itself: speed, memory, losses (issue 28, item 2).

    python bench/site_vs_lerobot_train.py [--policy smolvla pi05 groot] [--steps 20]
        [--batch-size 4] [--repeats 3] [--align-rng off|on|both] [--device cpu|cuda]
        [--work DIR] [--out PREFIX]

For each policy (a tiny real one, ``dvla.tiny``, on a 64 px synthetic LIBERO-like
dataset, ``make_synthetic_libero``) it runs, interleaved A B A B, each in its own child
process under the same environment (offline, one torch thread):

- A: ``lerobot-train`` for N steps (``bench/lerobot_train_ref.py``: the console
  script's function with its own argv parsing, its update_policy wrapped to record);
- B: one site doing N local steps in one round: the backend built as a site builds it
  (``build_backend`` from an ExperimentConfig with backend lerobot, the same pretrained
  directory, ``data.repo_id`` = the dataset, the shard's episodes, ``fl.rounds: 1``,
  ``fl.local_steps: N``, the batch size and seed), then ``backend.train(TrainPlan(0, N))``.

Same policy, shard (episodes 0-5: tasks 0 and 1), batch, recipe (the policy's preset on
both sides; the bench sets no lr, so the site takes the preset's too) and sampler seed:
the site seeds its round's sampler with ``_seed(seed, site_id, 0)``, so lerobot-train
runs with ``--seed`` equal to that value. steps/s is N over the step loop's wall time,
data loading included, on both sides; peak RSS is each child's own (``os.wait4``); on
CUDA the peak of ``torch.cuda.max_memory_allocated`` after each step.

Losses. ``--align-rng off`` compares the two runs as they are. Both seed with
``set_seed(round_seed)``, but lerobot-train does it before ``make_policy``, whose
constructors initialise every weight from torch's global generator before the
checkpoint's weights replace them, while the site does it when its round starts, after
the policy is built. The flow-matching noise and time of each forward come from that
generator, so the losses differ from step 0 although both see the same frames and
weights. (Checked on smolvla and pi0.5: with torch's RNG state restored after
``make_policy`` in lerobot-train and nothing else changed, the two sequences are equal,
max diff 0; restored around the dataset's creation instead, nothing changes.)
``--align-rng on`` re-seeds torch with ``round_seed`` right before the first update in both
children and changes nothing else; the sequences are then compared to ``--loss-tol``.
``both`` (the default) runs each mode. GR00T's recipe needs two lerobot-train flags
(``site_recipe_args``), and from the epoch's end its frames part: lerobot-train keeps the
short last batch (``drop_last=False``), the site drops it. The table gives the loss diff
over the steps before the frames part.

Targets (issue 28): site steps/s >= 0.95x lerobot-train's; site peak RSS <= lerobot-train's
+ 0.5 GB; on CPU with aligned RNG, the same losses to float tolerance. The bench prints
and writes the figures and whether each target is met; it asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import platform
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.gpu_smoke import cuda_or_reason  # noqa: E402
from bench.lerobot_train_ref import UpdateRecorder, run_child, run_lerobot_train  # noqa: E402
from bench.parity_summary import (  # noqa: E402
    RSS_TARGET_GB,
    SPEED_TARGET,
    format_gpu,
    format_table,
    format_update,
    notes,
    summarize,
)

POLICIES = ("smolvla", "pi05", "groot")
SITE_ID = "site-0"
SHARD = (0, 1, 2, 3, 4, 5)  # tasks 0 and 1 of the synthetic data (3 episodes per task)
DATASET_REPO_ID = "dvla/synthetic-libero"
DEFAULT_OUT = ROOT / "bench" / "results" / "site_vs_lerobot_train"


# ----------------------------------------------------------------------------- site side
def site_round_seed(seed: int, site_id: str = SITE_ID) -> int:
    """The seed of the site's round 0 (its sampler's and torch's), as the backend derives it."""
    from dvla.client.backends.lerobot_backend import _seed

    return _seed(seed, site_id, 0)


def run_site(
    policy: str,
    pretrained: Path,
    dataset_root: Path,
    episodes: Sequence[int],
    steps: int,
    batch_size: int,
    seed: int,
    out_dir: Path,
    device: str = "cpu",
    *,
    align_rng: bool = False,
) -> dict[str, Any]:
    """One site's round of ``steps`` local steps in a child; as run_lerobot_train's result."""
    spec = {
        "policy": policy,
        "pretrained": str(pretrained),
        "dataset": str(dataset_root),
        "episodes": [int(e) for e in episodes],
        "steps": steps,
        "batch_size": batch_size,
        "seed": seed,
        "device": device,
        "align_rng": align_rng,
        "state_dir": str(Path(out_dir) / "state"),
    }
    return run_child(Path(__file__), spec, out_dir)


def _site_child(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    from dvla.client.backend import TrainPlan
    from dvla.client.backends import SiteData, build_backend
    from dvla.common.config import parse_config

    exp = parse_config(
        {
            "name": f"parity-{spec['policy']}",
            "backend": {
                "name": "lerobot",
                "policy": spec["policy"],
                "pretrained": spec["pretrained"],
                "scope": "full",
                "batch_size": spec["batch_size"],
                "device": spec["device"],
                "seed": spec["seed"],
            },
            "data": {"repo_id": spec["dataset"]},
            "fl": {"rounds": 1, "local_steps": spec["steps"]},
        }
    )
    from lerobot.scripts import lerobot_train as lt

    round_seed = site_round_seed(spec["seed"])
    rec = UpdateRecorder(round_seed, spec["align_rng"])
    lt.update_policy = rec.wrap_update(lt.update_policy)
    backend = build_backend(
        exp,
        site_id=SITE_ID,
        data=SiteData(source=None, episodes=spec["episodes"]),
        state_dir=Path(spec["state_dir"]),
    )
    t, c = time.perf_counter(), time.process_time()
    result = backend.train(TrainPlan(round=0, local_steps=spec["steps"]))
    train_s, train_cpu_s = time.perf_counter() - t, time.process_time() - c
    if len(rec.losses) != spec["steps"]:
        # The site's step no longer reaches lerobot_train.update_policy through the module:
        # neither the aligned seed nor the CUDA peak per step would be what they claim.
        raise RuntimeError(
            f"the site ran {len(rec.losses)} lerobot update_policy calls, not {spec['steps']}"
        )
    losses = getattr(backend, "last_losses", None)
    losses_from = "backend.last_losses"
    if losses is None:
        losses, losses_from = rec.losses, "the bench's wrapper of update_policy"
    return {
        "side": "site",
        "device": spec["device"],
        "losses": [float(x) for x in losses],
        "losses_from": losses_from,
        "steps_per_s": float(result.metrics["steps_per_s"]),
        "train_s": train_s,
        # The whole train() call: the step loop and the round's small set-up and metrics.
        "loop_cpu_s": train_cpu_s,
        "train_loss": float(result.metrics["train_loss"]),
        "gpu_peak_bytes": max(rec.gpu_peaks) if rec.gpu_peaks else None,
        "round_seed": round_seed,
        "update_losses": rec.losses,  # the same steps read at update_policy (a cross-check)
        "update_s": rec.update_s,
        "update_cpu_s": rec.update_cpu_s,
        "batch_index": rec.batch_index,
    }


# ----------------------------------------------------------------------------- driver
def machine() -> dict[str, Any]:
    import torch

    return {
        "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "lerobot": importlib.metadata.version("lerobot"),
        "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def build_inputs(work: Path, policies: Sequence[str]) -> tuple[Path, dict[str, Path]]:
    """The synthetic dataset and each tiny policy under ``work`` (reused when there)."""
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    data = work / "data"
    if not (data / "meta" / "info.json").is_file():
        make_synthetic_libero(data, num_tasks=4, episodes_per_task=3, frames_per_episode=20)
    built = {}
    for p in policies:
        target = work / f"tiny-{p}"
        built[p] = (
            target if (target / "config.json").is_file() else build_tiny_policy(p, target, data)
        )
    return data, built


def site_recipe_args(policy: str, steps: int, device: str) -> list[str]:
    """lerobot-train flags that give it the recipe a site of ``fl.rounds: 1`` trains with.

    Only GR00T needs any: its warmup is ``ceil(max_steps * warmup_ratio)``, and lerobot-train
    keeps the checkpoint's ``max_steps`` (10,000 -> 500 warmup steps, whatever ``--steps``
    says), where the site sets it to rounds x local steps (``lerobot_recipe``); and GR00T
    autocasts to bf16 on any device when ``use_bf16`` is set, which the site turns off off
    CUDA (``lerobot_build.site_policy_config``). Without these flags the two runs differ
    by recipe, not by trainer.
    """
    if policy != "groot":
        return []
    return [
        f"--policy.max_steps={steps}",
        *([] if device == "cuda" else ["--policy.use_bf16=false"]),
    ]


def bench_policy(
    policy: str, pretrained: Path, data: Path, args: argparse.Namespace, align_rng: bool
) -> dict[str, Any]:
    lt_runs, site_runs = [], []
    seed = site_round_seed(args.seed)
    for rep in range(args.repeats):
        run_dir = args.work / "runs" / f"{policy}-{'aligned' if align_rng else 'asis'}-{rep}"
        shutil.rmtree(run_dir, ignore_errors=True)  # lerobot-train refuses an existing one
        common = (SHARD, args.steps, args.batch_size)
        lt_runs.append(
            run_lerobot_train(
                pretrained,
                data,
                DATASET_REPO_ID,
                *common,
                seed,
                run_dir / "lerobot-train",
                args.device,
                site_recipe_args(policy, args.steps, args.device),
                align_rng=align_rng,
            )
        )
        site_runs.append(
            run_site(
                policy,
                pretrained,
                data,
                *common,
                args.seed,
                run_dir / "site",
                args.device,
                align_rng=align_rng,
            )
        )
        print(
            f"  {policy} {'aligned' if align_rng else 'as is'} #{rep}: lerobot-train "
            f"{lt_runs[-1]['steps_per_s']:.2f} steps/s, site {site_runs[-1]['steps_per_s']:.2f}",
            flush=True,
        )
    return summarize(policy, align_rng, lt_runs, site_runs, args.loss_tol)


def write_results(rows: list[dict[str, Any]], args: argparse.Namespace, out: Path) -> None:
    info = machine()
    cmd = " ".join(["python bench/site_vs_lerobot_train.py", *sys.argv[1:]])
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"machine": info, "command": cmd, "settings": _settings(args), "rows": rows}
    out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    md = [
        "# A site's local steps against lerobot-train (bench/site_vs_lerobot_train.py)",
        "",
        f"{info['date_utc']} UTC, `{cmd}`; {info['platform']}, {info['cpu_count']} cores"
        f"{', ' + info['cuda_device'] if info['cuda_device'] else ''}; torch {info['torch']}, "
        f"lerobot {info['lerobot']}, Python {info['python']}.",
        "",
        f"Settings: {json.dumps(_settings(args))}. Median steps/s and max peak RSS over the "
        f"repeats; targets: ratio >= {SPEED_TARGET}, delta <= +{RSS_TARGET_GB} GB, loss diff "
        f'<= {args.loss_tol:g} (a miss is marked !). RNG "aligned": torch re-seeded '
        "right before the first update on both sides (`--align-rng`). lerobot-train flags "
        "added for the site's recipe: "
        + (
            "; ".join(
                f"{p}: `{' '.join(a)}`"
                for p in dict.fromkeys(r["policy"] for r in rows)
                if (a := site_recipe_args(p, args.steps, args.device))
            )
            or "none"
        )
        + ".",
        "",
        format_table(rows),
        "",
        "The update alone (`update_policy`, read by the same wrapper on both sides; median "
        "over every step of every repeat), and steps per CPU second of each child's loop "
        "(lerobot-train: first batch to last update; site: its `train()` call): CPU time "
        "is what a step costs whatever else runs on the machine, wall time is shared with it.",
        "",
        format_update(rows),
        "",
        format_gpu(rows),
        "",
        *(f"- {n}" for n in notes(rows)),
    ]
    text = re.sub(r"\n{3,}", "\n\n", "\n".join(md))  # no blank run where a table is empty
    out.with_suffix(".md").write_text(text.rstrip() + "\n")


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "steps": args.steps,
        "batch_size": args.batch_size,
        "repeats": args.repeats,
        "seed": args.seed,
        "device": args.device,
        "shard": list(SHARD),
        "image_px": 64,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", nargs="+", choices=POLICIES, default=["smolvla", "pi05"])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0, help="backend.seed of the site")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--align-rng", choices=("off", "on", "both"), default="both")
    p.add_argument("--loss-tol", type=float, default=1e-5)
    p.add_argument("--work", type=Path, default=None, help="reuse DIR (default: a temp dir)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="PREFIX of the .md/.json")
    args = p.parse_args(argv)
    if args.device == "cuda" and (why := cuda_or_reason()) is not None:
        print(f"site_vs_lerobot_train: skipped: {why}; run it on a machine with a CUDA GPU")
        return 0
    modes = {"off": [False], "on": [True], "both": [False, True]}[args.align_rng]
    with tempfile.TemporaryDirectory(prefix="dvla-parity-") as tmp:
        args.work = Path(args.work or tmp).resolve()
        data, pretrained = build_inputs(args.work, args.policy)
        rows = [
            bench_policy(policy, pretrained[policy], data, args, aligned)
            for policy in args.policy
            for aligned in modes
        ]
    print(format_table(rows))
    print(format_update(rows))
    if gpu := format_gpu(rows):
        print(gpu)
    for line in notes(rows):
        print(f"- {line}")
    write_results(rows, args, args.out)
    print(f"wrote {args.out.with_suffix('.md')} and .json")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        spec = json.loads(Path(sys.argv[2]).read_text())
        Path(spec["result"]).write_text(json.dumps(_site_child(spec), indent=1))
    else:
        sys.exit(main())
