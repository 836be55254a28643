"""A real-size SmolVLA round on CPU: memory per site against lerobot-train (issue 28, item 3).

    python bench/real_size_round.py [--work DIR] [--steps 2] [--timeout-s 3000]

Builds, in ``--work``, a small synthetic LIBERO-like dataset (``make_synthetic_libero``,
64 px images: SmolVLA pads and resizes them to its 512 px anyway) and a full-size SmolVLA
(``dvla.tiny.smolvla_full``: SmolVLM2-500M's published architecture, 450.0 M
parameters, random weights, ``load_vlm_weights=False``, full fine-tuning). Then:

(a) lerobot-train itself for ``--steps`` steps at batch 1 on site-0's shard
    (``bench/lerobot_train_ref.run_lerobot_train``; the child's peak RSS from os.wait4);
(b) one loopback round of ``decent-vla run``: a real ``dvla-server`` and two real
    ``dvla-client`` processes, the lerobot backend, ``--steps`` local steps at batch 1,
    scope ``full`` (the scope of configs/paper/smolvla_libero_fedavg.yaml), AdamW from the
    policy's preset. Every process of the run is sampled every 0.25 s; its peak RSS is
    the kernel's own high-water mark (``VmHWM`` in /proc/PID/status), read until it exits.
    A site that dies (the launcher notes it) stops the run; the report then says the round
    did not complete and gives the peaks reached.

Targets: the whole run completes on this 24 GB machine; each site's peak <= lerobot-train's
peak + 0.5 GB; the server's peak <= the fp32 master (scope numel x 4 bytes) + 0.5 GB.
Writes bench/results/real_size_round.{md,json}. One torch thread per process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import shutil
import struct
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.lerobot_train_ref import child_env, run_lerobot_train  # noqa: E402

RESULTS = ROOT / "bench" / "results"
GB = 1e9
MARGIN_BYTES = int(0.5 * GB)  # the allowance over lerobot-train / the master
REPO_ID = "dvla/synthetic-libero"
SITE0_EPISODES = [0, 1]
T0 = time.monotonic()


def say(msg: str) -> None:
    print(f"[{time.monotonic() - T0:7.1f}s] {msg}", flush=True)


# ----------------------------------------------------------------------------- assets
def _in_child(code: str) -> str:
    """Run ``code`` in a child Python (lerobot and the policy never load in this process,
    so its own RSS does not crowd the round); its stdout's last line."""
    r = subprocess.run(
        [sys.executable, "-c", "import torch; torch.set_num_threads(1)\n" + code],
        check=True,
        env=child_env(),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    return r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""


def build_assets(work: Path) -> tuple[Path, Path, dict[str, int]]:
    """The dataset and the full-size policy (each built once) and its meta-device counts."""
    data, policy = work / "data", work / "smolvla-full"
    if not data.exists():
        say("writing the synthetic dataset (2 tasks x 2 episodes x 20 frames, 64 px)")
        _in_child(
            "from pathlib import Path\n"
            "from dvla.client.dataset import make_synthetic_libero\n"
            f"make_synthetic_libero(Path({str(data)!r}), num_tasks=2, episodes_per_task=2,"
            " frames_per_episode=20)\n"
        )
    if not (policy / "model.safetensors").exists():
        say("building the full-size SmolVLA (random weights)")
        _in_child(
            "from pathlib import Path\n"
            "from dvla.tiny.smolvla_full import build_full_smolvla\n"
            f"build_full_smolvla(Path({str(policy)!r}), Path({str(data)!r}))\n"
        )
    say(f"policy: {policy} ({(policy / 'model.safetensors').stat().st_size / GB:.2f} GB)")
    counts = _in_child(
        "import json\nfrom pathlib import Path\n"
        "from dvla.tiny.smolvla_full import count_full_smolvla_meta\n"
        f"print(json.dumps(count_full_smolvla_meta(Path({str(policy / 'vlm')!r}))))\n"
    )
    return data, policy, json.loads(counts)


# ----------------------------------------------------------------------------- sampling
def _hwm_bytes(pid: int) -> int | None:
    """The process's peak resident set (VmHWM), or None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _label(proc: psutil.Process) -> str | None:
    try:
        argv = proc.cmdline()
    except psutil.Error:
        return None
    name = " ".join(argv)
    if "dvla-server" in name:
        return "server"
    if "dvla-client" in name and "--site-id" in argv:
        return argv[argv.index("--site-id") + 1]
    if "decent-vla" in name:
        return "launcher"
    return None


class PeakSampler:
    """Every process under ``root``, by role: the highest VmHWM seen before it exited."""

    def __init__(self, root: int, period_s: float = 0.25) -> None:
        self.root, self.period_s = psutil.Process(root), period_s
        self.peaks: dict[str, int] = {}
        self.current: dict[str, int] = {}
        self.peak_total = 0  # the largest sum of the run's RSS at one sample
        self._labels: dict[int, str | None] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> PeakSampler:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                procs = [self.root, *self.root.children(recursive=True)]
            except psutil.Error:
                procs = []
            now: dict[str, int] = {}
            for p in procs:
                if p.pid not in self._labels:
                    self._labels[p.pid] = _label(p)
                label = self._labels[p.pid]
                hwm = _hwm_bytes(p.pid)
                if label is None or hwm is None:
                    continue
                self.peaks[label] = max(self.peaks.get(label, 0), hwm)
                with contextlib.suppress(psutil.Error):
                    now[label] = p.memory_info().rss
            self.current = now
            self.peak_total = max(self.peak_total, sum(now.values()))
            # A sampling period, not synchronisation: VmHWM keeps the peak between reads.
            self._stop.wait(self.period_s)


# ----------------------------------------------------------------------------- the round
def run_round(work: Path, data: Path, policy: Path, steps: int, timeout_s: float) -> dict[str, Any]:
    import yaml

    out = work / "round"
    if out.exists():  # an earlier attempt's run directory, this bench's own
        shutil.rmtree(out)
    cfg = {
        "name": "smolvla-full-real-size",
        "backend": {
            "name": "lerobot",
            "policy": "smolvla",
            "pretrained": str(policy),
            "scope": "full",  # configs/paper/smolvla_libero_fedavg.yaml's scope
            "device": "cpu",
            "batch_size": 1,
        },
        "data": {"repo_id": str(data), "partitioning": {"num_clients": 2}},
        "fl": {"rounds": 1, "local_steps": steps},
        "server": {"done_grace_s": 10},
    }
    config = work / "round.yaml"
    config.write_text(yaml.safe_dump(cfg))
    log = work / "round.log"
    say(f"decent-vla run {config} (server + 2 sites; log {log})")
    t = time.monotonic()
    with log.open("wb") as f:
        proc = subprocess.Popen(
            [
                str(Path(sys.executable).parent / "decent-vla"),
                "run",
                str(config),
                "--out",
                str(out),
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=child_env(),
            stdin=subprocess.DEVNULL,
        )
        sampler = PeakSampler(proc.pid).start()
        last, failure = 0.0, None
        while proc.poll() is None:
            failure = failure or _site_failure(log)
            if failure or time.monotonic() - t > timeout_s:
                # A round needs both sites: with one gone the server would wait out
                # fl.round_timeout_s. decent-vla run stops its daemons on SIGTERM.
                say(f"  stopping the run: {failure or 'timeout'}")
                proc.terminate()
                proc.wait(120)
                break
            if time.monotonic() - last >= 15:
                last = time.monotonic()
                now = ", ".join(f"{k} {v / GB:.2f}" for k, v in sorted(sampler.current.items()))
                say(f"  round running {time.monotonic() - t:.0f}s; RSS GB: {now or '-'}")
            time.sleep(0.5)  # a display interval; the run's end is the process's exit
        sampler.stop()
    wall = time.monotonic() - t
    rounds = out / "server" / "rounds.jsonl"
    rows = [json.loads(x) for x in rounds.read_text().splitlines()] if rounds.exists() else []
    master = out / "server" / "checkpoints" / "round-000000" / "master.safetensors"
    return {
        "completed": proc.returncode == 0 and bool(rows),
        "returncode": proc.returncode,
        "failure": failure,
        "wall_s": wall,
        "peaks_bytes": dict(sampler.peaks),
        "peak_total_bytes": sampler.peak_total,
        "rounds": rows,
        "master": master_size(master) if master.exists() else None,
        "partition": json.loads((out / "partition.json").read_text()),
    }


def _site_failure(log: Path) -> str | None:
    """The launcher's note of a site that died (experiment/outcome.py's wording)."""
    for line in log.read_text(errors="replace").splitlines():
        if " was killed by signal " in line or " exited with code " in line:
            return line.strip()
    return None


def master_size(path: Path) -> dict[str, Any]:
    """numel and dtypes of the server's round-0 master (its safetensors header)."""
    with path.open("rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    numel, dtypes = 0, set()
    for name, e in header.items():
        if name == "__metadata__":
            continue
        count = 1
        for d in e["shape"]:
            count *= d
        numel += count
        dtypes.add(e["dtype"])
    return {"numel": numel, "dtypes": sorted(dtypes), "file_bytes": path.stat().st_size}


# ----------------------------------------------------------------------------- report
def verdicts(train_peak: int, rnd: dict[str, Any]) -> dict[str, Any]:
    peaks = rnd["peaks_bytes"]
    sites = {k: v for k, v in peaks.items() if k not in ("server", "launcher")}
    master_fp32 = rnd["master"]["numel"] * 4 if rnd["master"] else None
    server = peaks.get("server")
    return {
        "completed": rnd["completed"],
        "site_limit_bytes": train_peak + MARGIN_BYTES,
        "server_limit_bytes": master_fp32 + MARGIN_BYTES if master_fp32 else None,
        "master_fp32_bytes": master_fp32,
        "sites_ok": len(sites) == 2 and all(v <= train_peak + MARGIN_BYTES for v in sites.values()),
        "server_ok": bool(server and master_fp32 and server <= master_fp32 + MARGIN_BYTES),
        "sites": sites,
    }


def _gb(x: float | None) -> str:
    return "-" if x is None else f"{x / GB:.2f}"


def write_report(res: dict[str, Any]) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "real_size_round.json").write_text(json.dumps(res, indent=1) + "\n")
    v, t, r, n = res["verdict"], res["lerobot_train"], res["round"], res["params"]
    ok = lambda b: "met" if b else "NOT met"  # noqa: E731
    lines = [
        "# A real-size SmolVLA round on CPU (issue 28, item 3)",
        "",
        f"`python bench/real_size_round.py` on {res['machine']}, {res['date']}; "
        "GB = 10^9 bytes. Peak memory does not depend on what else runs; the wall "
        "times do (2 sites and the server share 2 cores).",
        "",
        f"Policy: full-size SmolVLA built offline (`dvla.tiny.smolvla_full`): "
        f"{n['total'] / 1e6:.1f} M parameters (action expert {n['expert'] / 1e6:.1f} M), "
        f"{n['trainable'] / 1e6:.1f} M trainable (full fine-tuning), fp32, random weights. "
        "Data: synthetic LIBERO (2 cameras of 64 px, padded and resized to SmolVLA's "
        "512 px; 8-d state; 7-d action; chunk 50).",
        f"Both sides: {res['steps']} steps at batch 1, AdamW from SmolVLA's preset, one torch "
        "thread per process. The round: `decent-vla run`, 1 round, 2 sites, the lerobot "
        "backend, scope `full` (the scope of configs/paper/smolvla_libero_fedavg.yaml; its "
        "rename_map/empty_cameras map the hub checkpoint's camera names and are not used "
        "for this locally built policy).",
        "",
        "| process | peak RSS (GB) | target (GB) | |",
        "|---|---:|---:|---|",
        f"| lerobot-train ({res['steps']} steps) | {_gb(t['peak_rss_bytes'])} | | reference |",
    ]
    for sid, peak in sorted(v["sites"].items()):
        lines.append(
            f"| site `{sid}` | {_gb(peak)} | <= {_gb(v['site_limit_bytes'])} "
            f"| {ok(peak <= v['site_limit_bytes'])} |"
        )
    lines += [
        f"| server | {_gb(r['peaks_bytes'].get('server'))} | <= "
        f"{_gb(v['server_limit_bytes'])} | {ok(v['server_ok'])} |",
        f"| launcher (`decent-vla run`) | {_gb(r['peaks_bytes'].get('launcher'))} | | |",
        f"| the run's processes together (largest sampled sum) | "
        f"{_gb(r['peak_total_bytes'])} | | |",
        "",
        f"Round completed: **{'yes' if r['completed'] else 'no'}**"
        + (f" ({r['failure']})" if r["failure"] else "")
        + f"; sites {ok(v['sites_ok'])}; server {ok(v['server_ok'])}.",
    ]
    if r["master"]:
        lines.append(
            f"Master: {r['master']['numel'] / 1e6:.1f} M elements (the scope: SmolVLA's "
            f"trainable parameters), fp32 {_gb(v['master_fp32_bytes'])} GB."
        )
    if r["rounds"]:
        row = r["rounds"][-1]
        lines.append(f"Round 1: train_loss {row.get('train_loss')}, sites {row.get('num_sites')}.")
    lines += [
        f"Wall: lerobot-train child {t['child_wall_s']:.0f} s ({t['steps_per_s']:.4f} "
        f"steps/s, losses {', '.join(f'{x:.4f}' for x in t['losses'])}); the round "
        f"{r['wall_s']:.0f} s.",
        "",
        "Peak RSS is the kernel's high-water mark: for lerobot-train os.wait4's ru_maxrss, "
        "for the round's processes VmHWM in /proc/PID/status, sampled every 0.25 s until "
        "each exits. Each figure includes the libraries every torch process maps "
        "(about 0.5 GB).",
    ]
    (RESULTS / "real_size_round.md").write_text("\n".join(lines) + "\n")


def lerobot_train_ref(work: Path, policy: Path, data: Path, steps: int) -> dict[str, Any]:
    """lerobot-train on site-0's shard, once per work dir (its result is kept)."""
    cached = work / "lerobot_train_ref.json"
    if cached.exists():
        say(f"lerobot-train: reusing {cached}")
        out: dict[str, Any] = json.loads(cached.read_text())
        return out
    ref = work / "lerobot-train-ref"
    if ref.exists():
        shutil.rmtree(ref)
    # task_round_robin over 2 clients: site-0 owns task 0, the synthetic data's
    # episodes 0 and 1 (episodes are written task by task); checked against
    # the run's partition.json in main().
    say(f"lerobot-train, {steps} steps at batch 1, episodes [0, 1] (a child)")
    train = run_lerobot_train(policy, data, REPO_ID, SITE0_EPISODES, steps, 1, 0, ref)
    cached.write_text(json.dumps(train, indent=1))
    return train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/real_size_round"))
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--timeout-s", type=float, default=3000.0)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    data, policy, params = build_assets(a.work)
    say(f"parameters (meta): {params}")
    train = lerobot_train_ref(a.work, policy, data, a.steps)
    say(f"lerobot-train peak RSS {train['peak_rss_bytes'] / GB:.2f} GB, losses {train['losses']}")
    rnd = run_round(a.work, data, policy, a.steps, a.timeout_s)
    say(
        f"round {'completed' if rnd['completed'] else 'did NOT complete'} in "
        f"{rnd['wall_s']:.0f}s; peaks GB: "
        + ", ".join(f"{k} {v / GB:.2f}" for k, v in sorted(rnd["peaks_bytes"].items()))
    )
    site0 = next(c for c in rnd["partition"]["clients"] if c["site_id"] == "site-0")
    if list(site0["train_episodes"]) != SITE0_EPISODES:
        say(f"WARNING: site-0 trained episodes {site0['train_episodes']}, lerobot-train [0, 1]")
    res = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.machine()}, {psutil.cpu_count()} cores, "
        f"{psutil.virtual_memory().total / GB:.1f} GB RAM, no GPU used",
        "steps": a.steps,
        "params": params,
        "lerobot_train": train,
        "round": rnd,
    }
    res["verdict"] = verdicts(train["peak_rss_bytes"], rnd)
    write_report(res)
    say(f"wrote {RESULTS / 'real_size_round.md'}")


if __name__ == "__main__":
    main()
