"""Lossy delta codecs (issue 26): bytes per round, CPU cost, convergence, against bf16.

    python bench/codecs.py [--part size cost convergence] [--rounds 30] [--steps 20 250]
                           [--cost-elems 64e6] [--variants ...] [--broadcast-int8]
                           [--work DIR]

About 25 minutes here for all three parts (convergence: six 30-round runs of 2-7 min).

- size: raw and wire bytes per element of a round's delta under each codec, from real
  deltas (the demo's tiny SmolVLA after 20 and 250 local steps, trained - initial over its
  scope) and a synthetic normal delta of std 0.02, cast and chunked as a site sends them
  (ScopeStream's delta chunks, ChunkEncoder, the stream format of common/streams.py),
  times the paper scopes' parameter counts (experiment/payload.py, full-size, meta device).
- cost: CPU seconds (time.process_time) per GB of float32 delta: the site's encode
  (coded_delta_chunk with its error-feedback residual, then zstd) and the server's receive
  (decode_chunk, codec.check) and fold (aggregate over SpooledUpdate(..., codec)).
- convergence: `decent-vla run` (real dvla-server and dvla-client processes) of the demo's
  tiny SmolVLA at 2 sites for each codec: train and hold-out loss per round, wire bytes.

Each part writes bench/results/codecs_<part>.json; bench/results/codecs.md and the PNGs
are rebuilt from the parts present. Prints figures, asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from codecs_report import RESULTS, machine, write_report  # noqa: E402

from dvla.client.scope_stream import ScopeStream  # noqa: E402
from dvla.common.codec import ChunkEncoder, decode_chunk  # noqa: E402
from dvla.common.config import TransferConfig, parse_config  # noqa: E402
from dvla.common.streams import scope_format  # noqa: E402
from dvla.common.tensors import Manifest, TensorSpec  # noqa: E402

BIN = Path(sys.executable).parent
GB = 1e9  # bytes of float32 delta: 250 M elements

# Codec settings as an experiment writes them (transfer.delta_codec); defaults otherwise.
VARIANTS: dict[str, Any] = {
    "bf16": "bf16",
    "int8+EF": "int8",
    "int4+EF": "int4",
    "nf4+EF": "nf4",
    "topk 1%+EF": "topk",
    "topk 1%": {"name": "topk", "error_feedback": False},
}
SIZE_VARIANTS = ["bf16", "int8+EF", "int4+EF", "nf4+EF", "topk 1%+EF"]
CONVERGENCE_VARIANTS = ["bf16", "int8+EF", "int4+EF", "topk 1%+EF", "topk 1%"]
# The paper configs whose full-size federated scope each row scales to.
SCOPES = {
    "SmolVLA LoRA": "smolvla_libero_lora",
    "SmolVLA full": "smolvla_libero_fedavg",
    "GR00T action head": "groot_libero_fedavg",
    "pi0.5 action head": "pi05_libero_personal_action_head",
}


def transfer_of(variant: str, broadcast: str | None = None) -> TransferConfig:
    t: dict[str, Any] = {"delta_codec": VARIANTS[variant]}
    if broadcast:
        t["broadcast_codec"] = broadcast
    exp = parse_config(
        {"name": "codecs", "backend": {"name": "numpy", "shapes": [[4]]}, "transfer": t}
    )
    return exp.transfer


class ArrayDelta:
    """The part of a PolicyBackend the site's delta chunks read: one flat float32 delta."""

    def __init__(self, delta: np.ndarray) -> None:
        self.delta = delta

    def read_delta(self, name: str, start: int, stop: int) -> np.ndarray:
        return self.delta[start:stop]


class SiteEncoder:
    """A round's delta chunks as client/site.py's _delta_chunks makes them, then zstd."""

    def __init__(self, transfer: TransferConfig, delta: np.ndarray) -> None:
        n = delta.size
        self.manifest = Manifest.of([TensorSpec("delta", (n,), "float32")])
        self.fmt = scope_format(transfer, self.manifest, "delta")
        self.codec = transfer.codec("delta")
        self.stream = ScopeStream(self.manifest, ArrayDelta(delta), transfer.chunk_size_bytes)  # type: ignore[arg-type]
        self.encoder = ChunkEncoder(self.fmt, transfer.zstd_level)
        ef = self.codec is not None and self.codec.error_feedback
        self.residual_in = np.zeros(n, np.float32) if ef else None
        self.residual_out = np.empty(n, np.float32) if ef else None

    def raw_chunk(self, seq: int) -> memoryview:
        c = self.codec
        if c is None:
            return self.stream.delta_chunk(seq)
        return self.stream.coded_delta_chunk(
            seq, c, self.fmt.chunk_size, self.residual_in, self.residual_out
        )

    def round(self, sink: Any = None) -> tuple[int, int]:
        """(raw bytes, wire bytes) of one round's upload; ``sink(seq, raw, chunk)`` sees
        each chunk."""
        raw = wire = 0
        for seq in range(self.fmt.num_chunks):
            r = self.raw_chunk(seq)
            ch = self.encoder.encode(seq, r)
            raw, wire = raw + ch.raw_length, wire + len(ch.frame)
            if sink is not None:
                sink(seq, r, ch)
        return raw, wire


# --------------------------------------------------------------------------- size
def tiny_deltas(steps: list[int], work: Path) -> dict[str, np.ndarray]:
    """The demo's tiny SmolVLA on site-0's shard: trained - initial over its scope after
    each cumulative step count (one run of local steps, as one long round)."""
    import torch

    from dvla.client.backend import TrainPlan
    from dvla.client.backends import SiteData, build_backend
    from dvla.experiment.cli import ensure_demo_assets

    torch.set_num_threads(1)
    assets = work / "assets"
    ensure_demo_assets(assets)
    exp = parse_config(_demo_config(assets, rounds=1, codec="bf16"))
    backend: Any = build_backend(
        exp,
        site_id="site-0",
        data=SiteData(source=None, episodes=list(range(8))),
        state_dir=work / "size-site",
    )
    names = [s.name for s in backend.manifest().tensors]
    out, done = {}, 0
    for total in sorted(steps):
        res = backend.train(TrainPlan(round=0, local_steps=total - done))
        done = total
        out[f"tiny SmolVLA, {total} steps"] = np.concatenate(
            [np.asarray(res.delta[k], np.float32).ravel() for k in names]
        )
    return out


def part_size(a: argparse.Namespace, work: Path) -> dict[str, Any]:
    from dvla.common.config import load_config
    from dvla.experiment.payload import payload_report

    counts = {
        k: payload_report(load_config(ROOT / "configs" / "paper" / f"{c}.yaml"))["scope_params"]
        for k, c in SCOPES.items()
    }
    print("scope parameter counts:", counts, flush=True)
    deltas = tiny_deltas(a.steps, work)
    rng = np.random.default_rng(0)
    deltas["synthetic N(0, 0.02)"] = (
        rng.standard_normal(int(a.size_elems), np.float32) * 0.02
    ).astype(np.float32)
    raw_scope = {}  # exact: fixed-size records (bf16: 2 bytes an element)
    for v in SIZE_VARIANTS:
        codec = transfer_of(v).codec("delta")
        raw_scope[v] = {
            k: 2 * n if codec is None else codec.stream_bytes(n) for k, n in counts.items()
        }
    rows = []
    for dname, d in deltas.items():
        rms = float(np.sqrt(np.mean(d.astype(np.float64) ** 2)))
        for v in SIZE_VARIANTS:
            raw, wire = SiteEncoder(transfer_of(v), d).round()
            rows.append(
                {
                    "delta": dname,
                    "numel": int(d.size),
                    "rms": rms,
                    "variant": v,
                    "raw_per_elem": raw / d.size,
                    "wire_per_elem": wire / d.size,
                }
            )
            print(
                f"{dname:<26} {v:<11} raw {raw / d.size:.4f} B/elem  "
                f"wire {wire / d.size:.4f} B/elem",
                flush=True,
            )
    return {"counts": counts, "raw_scope": raw_scope, "rows": rows}


# --------------------------------------------------------------------------- cost
def part_cost(a: argparse.Namespace, work: Path) -> dict[str, Any]:
    from dvla.common.config import FedAvgConfig
    from dvla.common.memory import tune_malloc
    from dvla.server.aggregate import SpooledUpdate, aggregate
    from dvla.server.strategies import build_strategy

    tune_malloc()
    n = int(a.cost_elems)
    rng = np.random.default_rng(1)
    deltas = [(rng.standard_normal(n, np.float32) * 0.02).astype(np.float32) for _ in range(2)]
    rows = []
    for v in [*SIZE_VARIANTS, "topk 1%"]:
        t = transfer_of(v)
        codec = t.codec("delta")
        ups, site_s, recv_s, wire = [], 0.0, 0.0, 0
        # Untimed: numba compiles the bf16 kernels on first use, zstd sizes its contexts.
        SiteEncoder(t, deltas[0][: 1 << 22]).round()
        for i, d in enumerate(deltas):
            enc = SiteEncoder(t, d)
            if enc.residual_in is not None:  # a later round: the residual of the one before
                enc.residual_in[:] = rng.standard_normal(n, np.float32) * 1e-3
            frames: list[Any] = []
            t0 = time.process_time()
            _, w = enc.round(lambda seq, raw, ch, keep=frames: keep.append(ch))
            site_s += time.process_time() - t0
            wire += w
            path = work / f"cost-{i}.spool"
            t0 = time.process_time()
            with open(path, "wb") as f:
                for ch in frames:
                    body = decode_chunk(
                        enc.fmt,
                        ch.seq,
                        ch.seq,
                        ch.raw_offset,
                        ch.raw_length,
                        ch.frame,
                        ch.raw_xxh3_64,
                    )
                    if codec is not None:
                        codec.check(
                            np.frombuffer(body, np.uint8), ch.raw_offset // codec.record_bytes
                        )
                    f.write(body)
            recv_s += time.process_time() - t0
            ups.append(SpooledUpdate(f"site-{i}", path, 100.0 + i, codec))
            frames.clear()
        strategy = build_strategy(FedAvgConfig())
        master = np.zeros(n, np.float32)
        state = {k: np.zeros_like(master) for k in strategy.state_names}
        aggregate(master, ups, strategy, state, 1)  # page cache and buffers warm
        t0 = time.process_time()
        aggregate(master, ups, strategy, state, 2)
        fold_s = time.process_time() - t0
        gb = 2 * n * 4 / GB
        rows.append(
            {
                "variant": v,
                "numel": n,
                "sites": 2,
                "site_s_per_gb": site_s / gb,
                "receive_s_per_gb": recv_s / gb,
                "fold_s_per_gb": fold_s / gb,
                "wire_per_elem": wire / (2 * n),
            }
        )
        print(
            f"{v:<11} site encode {site_s / gb:6.2f} s/GB  server receive "
            f"{recv_s / gb:6.2f} s/GB  fold {fold_s / gb:6.2f} s/GB  "
            f"wire {wire / (2 * n):.3f} B/elem",
            flush=True,
        )
        for p in work.glob("cost-*.spool"):
            p.unlink()
    return {"rows": rows}


# --------------------------------------------------------------------------- convergence
def _demo_config(
    assets: Path, rounds: int, codec: Any, broadcast: str | None = None
) -> dict[str, Any]:
    cfg: dict[str, Any] = yaml.safe_load((ROOT / "configs" / "demo.yaml").read_text())
    cfg["backend"]["pretrained"] = str(assets / "tiny-smolvla")
    cfg["data"]["repo_id"] = str(assets / "libero-synth")
    cfg["fl"]["rounds"] = rounds
    cfg["transfer"]["delta_codec"] = codec
    if broadcast:
        cfg["transfer"]["broadcast_codec"] = broadcast
    return cfg


def part_convergence(a: argparse.Namespace, work: Path) -> dict[str, Any]:
    from dvla.experiment.cli import ensure_demo_assets

    assets = work / "assets"
    ensure_demo_assets(assets)
    variants: list[tuple[str, str | None]] = [(v, None) for v in a.variants]
    if a.broadcast_int8:
        variants.append(("int8+EF", "int8"))
    runs = {}
    for v, bc in variants:
        label = v if bc is None else f"{v}, int8 broadcast"
        cfg = _demo_config(assets, a.rounds, VARIANTS[v], bc)
        cfg["name"] = "codecs-" + "".join(c if c.isalnum() else "-" for c in label)
        d = work / "runs" / cfg["name"]
        d.mkdir(parents=True, exist_ok=True)
        (d / "exp.yaml").write_text(yaml.safe_dump(cfg))
        t0 = time.perf_counter()
        proc = subprocess.run(
            [str(BIN / "decent-vla"), "run", str(d / "exp.yaml"), "--out", str(d / "run")],
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t0
        rows = (
            [
                json.loads(x)
                for x in (d / "run" / "server" / "rounds.jsonl").read_text().splitlines()
                if x.strip()
            ]
            if (d / "run" / "server" / "rounds.jsonl").exists()
            else []
        )
        keep = (
            "round",
            "train_loss",
            "val_loss",
            "bytes_up_raw",
            "bytes_up_wire",
            "bytes_down_raw",
            "bytes_down_wire",
        )
        runs[label] = {
            "exit": proc.returncode,
            "wall_s": wall,
            "dir": str(d / "run"),
            "rounds": [{k: r.get(k) for k in keep} for r in rows],
        }
        last = rows[-1] if rows else {}
        print(
            f"{label:<26} exit {proc.returncode}  {len(rows)} rounds  {wall:.0f} s  "
            f"final val {last.get('val_loss')}  train {last.get('train_loss')}",
            flush=True,
        )
        if proc.returncode != 0:
            print(proc.stdout[-2000:], proc.stderr[-2000:], sep="\n")
    master_drift(runs)
    return {"runs": runs, "rounds": a.rounds}


def master_drift(runs: dict[str, Any]) -> None:
    """Each run's final master against the bf16 run's: the rms of the difference and the
    fraction of its bf16 image (what the next broadcast would send) that differs."""
    from safetensors.numpy import load_file

    from dvla.common.tensors import f32_to_bf16_bits

    def final(run: dict[str, Any]) -> np.ndarray | None:
        ckpts = sorted((Path(run["dir"]) / "server" / "checkpoints").glob("round-*"))
        if not ckpts:
            return None
        t = load_file(str(ckpts[-1] / "master.safetensors"))
        return np.concatenate([t[k].ravel().astype(np.float32) for k in sorted(t)])

    base = final(runs["bf16"]) if "bf16" in runs else None
    for run in runs.values():
        x = final(run)
        if base is None or x is None or x.shape != base.shape:
            continue
        run["master_rms"] = float(np.sqrt(np.mean(base.astype(np.float64) ** 2)))
        run["master_rms_diff"] = float(np.sqrt(np.mean((x - base).astype(np.float64) ** 2)))
        run["bf16_differs"] = float(np.mean(f32_to_bf16_bits(x) != f32_to_bf16_bits(base)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--part",
        nargs="+",
        choices=["size", "cost", "convergence"],
        default=["size", "cost", "convergence"],
    )
    ap.add_argument("--rounds", type=int, default=30, help="convergence: federation rounds")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=CONVERGENCE_VARIANTS)
    ap.add_argument(
        "--broadcast-int8",
        action="store_true",
        help="convergence: add int8+EF with transfer.broadcast_codec int8",
    )
    ap.add_argument(
        "--steps",
        type=int,
        nargs="+",
        default=[20, 250],
        help="size: local steps of the tiny deltas",
    )
    ap.add_argument("--size-elems", type=float, default=4e6, help="size: synthetic delta elements")
    ap.add_argument(
        "--cost-elems", type=float, default=64e6, help="cost: elements per site (2 sites)"
    )
    ap.add_argument(
        "--work", type=Path, help="where assets and runs go (default: a temporary directory)"
    )
    a = ap.parse_args()
    RESULTS.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="dvla-codecs-") as tmp:
        work = a.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for part in a.part:
            t0 = time.perf_counter()
            fn = {"size": part_size, "cost": part_cost, "convergence": part_convergence}[part]
            out = fn(a, work)
            out["command"] = "python bench/codecs.py " + " ".join(sys.argv[1:])
            out["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
            out["seconds"] = time.perf_counter() - t0
            out["machine"] = machine()
            (RESULTS / f"codecs_{part}.json").write_text(json.dumps(out, indent=1) + "\n")
    print(write_report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
