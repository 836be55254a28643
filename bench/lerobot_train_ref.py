"""lerobot-train itself, run in a child process and measured (issue 28, item 2).

    sys.path.insert(0, REPO_ROOT)
    from bench.lerobot_train_ref import run_lerobot_train
    r = run_lerobot_train(policy_path, dataset_root, repo_id, episodes, steps, batch_size,
                          seed, out_dir)   # -> {"losses": [...], "steps_per_s": ..., ...}

The child calls ``lerobot.scripts.lerobot_train.main()`` (the ``lerobot-train`` console
script's own function, with its own draccus parsing of ``sys.argv``) on a local
pretrained directory and a local LeRobotDataset. Two module globals of lerobot_train are
wrapped to record, and change nothing they compute:

- ``update_policy``: after each call, ``train_metrics.loss.val`` (the step's
  ``loss.item()``), the call's wall and CPU time, the batch's frame indices (``index``)
  and, on CUDA, ``max_memory_allocated`` (which update_policy itself resets at the start
  of every step);
- ``cycle``: stamps the first batch request, where the training loop starts.

steps/s is N over the loop, from that first batch request (data loading included) to the
return of the N-th update. The parent reads the child's own peak RSS from ``os.wait4``
on that child (not RUSAGE_CHILDREN, which would mix in every child so far).

Two things besides recording happen in the child, both no-ops for a published checkpoint:
the run is built inside ``build_context(policy_path)`` (a tiny pi0.5 keeps its sizes in a
sidecar because lerobot reads them from code, ``lerobot_sidecar``), and with
``align_rng`` torch is re-seeded with ``seed`` right before the first update (the parity
bench's explicit mode; ``site_vs_lerobot_train.py`` documents why).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

# Both children of the parity bench run under the same environment: offline, one thread
# (on 2 shared cores torch's default of 2 threads makes step times swing 100-fold).
CHILD_ENV = {
    "HF_HUB_OFFLINE": "1",
    "HF_DATASETS_OFFLINE": "1",
    "TRANSFORMERS_OFFLINE": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "TOKENIZERS_PARALLELISM": "false",
    "WANDB_MODE": "disabled",
}


def child_env() -> dict[str, str]:
    env = {**os.environ, **CHILD_ENV}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


def lerobot_train_argv(
    policy_path: Path,
    dataset_root: Path,
    repo_id: str,
    episodes: Sequence[int],
    steps: int,
    batch_size: int,
    seed: int,
    output_dir: Path,
    device: str = "cpu",
    extra_args: Sequence[str] = (),
) -> list[str]:
    """The lerobot-train command line (argv[1:]) for a local checkpoint and dataset."""
    eps = ",".join(str(int(e)) for e in episodes)
    return [
        f"--policy.path={policy_path}",
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={dataset_root}",
        f"--dataset.episodes=[{eps}]",
        f"--batch_size={batch_size}",
        f"--steps={steps}",
        f"--seed={seed}",
        f"--log_freq={steps}",
        "--save_checkpoint=false",
        "--wandb.enable=false",
        "--num_workers=0",
        f"--output_dir={output_dir}",
        *extra_args,
    ]


def run_child(
    script: Path, spec: dict[str, Any], out_dir: Path, timeout_s: float = 1800.0
) -> dict[str, Any]:
    """Run ``python script --child SPEC`` and return its result JSON plus its peak RSS.

    The child writes ``spec["result"]``; its stdout and stderr go to ``out_dir/child.log``,
    whose tail is in the error when it fails.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result_path = out_dir / "result.json"
    spec_path = out_dir / "spec.json"
    spec_path.write_text(json.dumps({**spec, "result": str(result_path)}, indent=1))
    log_path = out_dir / "child.log"
    t0 = time.perf_counter()
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, str(script), "--child", str(spec_path)],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=child_env(),
            cwd=ROOT,
        )
        killer = threading.Timer(timeout_s, proc.kill)
        killer.start()
        try:
            # wait4 on this pid: the child's own rusage (ru_maxrss is KiB on Linux).
            _, status, usage = os.wait4(proc.pid, 0)
        finally:
            killer.cancel()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0 or not result_path.is_file():
        tail = log_path.read_text(errors="replace")[-3000:]
        raise RuntimeError(
            f"{script.name} child exited with {proc.returncode} (log {log_path}):\n{tail}"
        )
    result: dict[str, Any] = json.loads(result_path.read_text())
    result["peak_rss_bytes"] = int(usage.ru_maxrss) * 1024
    result["child_wall_s"] = time.perf_counter() - t0
    return result


def run_lerobot_train(
    policy_path: Path,
    dataset_root: Path,
    repo_id: str,
    episodes: Sequence[int],
    steps: int,
    batch_size: int,
    seed: int,
    out_dir: Path,
    device: str = "cpu",
    extra_args: Sequence[str] = (),
    *,
    align_rng: bool = False,
) -> dict[str, Any]:
    """lerobot-train for ``steps`` steps in a child; its per-step losses, steps/s, peak RSS.

    ``out_dir`` gets the child's spec, log and result; lerobot-train's own output
    directory is ``out_dir/lerobot-train``, which must not exist yet (lerobot-train
    refuses an existing one unless resuming).
    """
    out_dir = Path(out_dir)
    argv = lerobot_train_argv(
        policy_path,
        dataset_root,
        repo_id,
        episodes,
        steps,
        batch_size,
        seed,
        out_dir / "lerobot-train",
        device,
        extra_args,
    )
    spec = {
        "argv": argv,
        "policy_path": str(policy_path),
        "steps": steps,
        "seed": seed,
        "align_rng": align_rng,
    }
    return run_child(Path(__file__), spec, out_dir)


# ----------------------------------------------------------------------------- child
class UpdateRecorder:
    """What the wrapped lerobot_train globals see: per-step loss, duration, CUDA peak.

    The parity bench's site child wraps the same ``update_policy`` (the site's step calls
    lerobot's, looked up in lerobot_train at each call), so both sides are read alike.
    """

    def __init__(self, seed: int, align_rng: bool) -> None:
        self.seed, self.align_rng = seed, align_rng
        self.losses: list[float] = []
        self.update_s: list[float] = []
        # CPU seconds of this process (one torch thread, no loader workers): what a step
        # costs whatever else runs on the machine, where wall time is shared with it.
        self.update_cpu_s: list[float] = []
        self.gpu_peaks: list[int] = []
        self.batch_index: list[list[int]] = []  # each step's frame indices: the data order
        self.loop_t0: float | None = None
        self.loop_t1: float | None = None
        self.loop_cpu0 = self.loop_cpu1 = 0.0

    def wrap_update(self, real: Any) -> Any:
        import torch

        def update_policy(train_metrics: Any, *args: Any, **kwargs: Any) -> Any:
            if self.align_rng and not self.losses:
                torch.manual_seed(self.seed)
            batch = kwargs.get("batch", args[1] if len(args) > 1 else None)
            if isinstance(batch, dict) and "index" in batch:
                self.batch_index.append([int(i) for i in batch["index"].reshape(-1).tolist()])
            t, c = time.perf_counter(), time.process_time()
            out = real(train_metrics, *args, **kwargs)
            self.loop_cpu1 = time.process_time()
            self.update_cpu_s.append(self.loop_cpu1 - c)
            self.update_s.append(time.perf_counter() - t)
            self.losses.append(float(out[0].loss.val))
            if torch.cuda.is_available():
                self.gpu_peaks.append(int(torch.cuda.max_memory_allocated()))
            self.loop_t1 = time.perf_counter()
            return out

        return update_policy

    def wrap_cycle(self, real: Any) -> Any:
        def cycle(iterable: Any) -> Any:
            inner = real(iterable)
            # A generator's body starts at the first next(): the loop's first batch request.
            self.loop_t0, self.loop_cpu0 = time.perf_counter(), time.process_time()
            yield from inner

        return cycle

    def result(self, device: str) -> dict[str, Any]:
        if self.loop_t0 is None or self.loop_t1 is None:
            raise RuntimeError("lerobot-train ran no training step (its loop never started)")
        loop_s = max(self.loop_t1 - self.loop_t0, 1e-9)
        return {
            "side": "lerobot-train",
            "device": device,
            "losses": self.losses,
            "update_s": self.update_s,
            "update_cpu_s": self.update_cpu_s,
            "batch_index": self.batch_index,
            "loop_s": loop_s,
            "loop_cpu_s": self.loop_cpu1 - self.loop_cpu0,
            "steps_per_s": len(self.losses) / loop_s,
            "gpu_peak_bytes": max(self.gpu_peaks) if self.gpu_peaks else None,
        }


def _child(spec_path: Path) -> None:
    spec = json.loads(Path(spec_path).read_text())
    import torch

    torch.set_num_threads(1)
    from lerobot.scripts import lerobot_train as lt

    from dvla.client.backends.lerobot_sidecar import build_context

    rec = UpdateRecorder(int(spec["seed"]), bool(spec["align_rng"]))
    lt.update_policy = rec.wrap_update(lt.update_policy)
    lt.cycle = rec.wrap_cycle(lt.cycle)
    sys.argv = ["lerobot-train", *spec["argv"]]
    with build_context(spec["policy_path"]):
        lt.main()
    if len(rec.losses) != int(spec["steps"]):
        raise RuntimeError(f"lerobot-train ran {len(rec.losses)} updates, not {spec['steps']}")
    device = next(a.split("=", 1)[1] for a in spec["argv"] if a.startswith("--policy.device="))
    out = rec.result(device)
    out["argv"] = spec["argv"]
    Path(spec["result"]).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        _child(Path(sys.argv[2]))
    else:
        sys.exit("usage: lerobot_train_ref.py --child SPEC.json (run_lerobot_train starts it)")
