"""What the runtime tests compare: one experiment file under each runtime, and the figures
that must agree (the final fp32 master's bytes, rounds.jsonl less its timings)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import yaml

from tests.procs import decent_vla

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tests" / "numpy_2sites.yaml"
# Per-round figures that depend on the clock, not on the federation.
TIMINGS = {"duration_s", "aggregation_s", "broadcast_s", "steps_per_s"}
KV = re.compile(r"(\w+)=(\d+)")


def experiment(
    tmp: Path,
    strategy: dict[str, Any],
    execution: str,
    mode: str | None,
    transfer: dict[str, Any] | None = None,
    privacy: dict[str, Any] | None = None,
) -> Path:
    """configs/tests/numpy_2sites.yaml with this strategy and runtime, and ``transfer``'s
    keys (a ``delta_codec``, say) over its transfer section (``privacy``: its privacy
    section)."""
    cfg = yaml.safe_load(CONFIG.read_text())
    if privacy is not None:
        cfg["privacy"] = privacy
    cfg["fl"]["strategy"] = strategy
    cfg["fl"]["execution"] = execution
    if mode is not None:
        cfg["fl"]["runtime_mode"] = mode
    cfg["transfer"] = {**cfg["transfer"], **(transfer or {})}
    path = tmp / f"{execution}-{mode or 'own'}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def run(
    tmp: Path,
    strategy: dict[str, Any],
    execution: str,
    mode: str | None = None,
    transfer: dict[str, Any] | None = None,
    privacy: dict[str, Any] | None = None,
) -> Path:
    """`decent-vla run` of that experiment; its run directory."""
    out = tmp / f"run-{execution}-{mode or 'own'}"
    path = experiment(tmp, strategy, execution, mode, transfer, privacy)
    r = decent_vla("run", str(path), "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr + tails(out)
    return out


def master(out: Path) -> bytes:
    return (out / "server" / "checkpoints" / "round-000003" / "master.safetensors").read_bytes()


def figures(out: Path) -> list[dict[str, Any]]:
    def strip(d: dict[str, Any]) -> dict[str, Any]:
        return {k: strip(v) if isinstance(v, dict) else v for k, v in d.items() if k not in TIMINGS}

    rows = (out / "server" / "rounds.jsonl").read_text().splitlines()
    return [strip(json.loads(x)) for x in rows]


def bytes_up(out: Path) -> list[int]:
    """Each round's upload bytes on the wire, all sites together (rounds.jsonl)."""
    return [int(row["bytes_up_wire"]) for row in figures(out)]


def split_messages(out: Path) -> dict[str, int]:
    """The tasks a push runtime's driver sent, by kind (its ``push.messages`` log line):
    ``part`` and ``pull`` count a scope carried in parts (runtimes/push/parts.py)."""
    for p in sorted((out / "logs").glob("*.log")):
        for line in p.read_text(errors="replace").splitlines():
            if "push.messages" not in line:
                continue
            # JSON where we configured the logs; structlog's console form under NVFlare's.
            event = json.loads(line) if line.startswith("{") else dict(KV.findall(line))
            return {k: int(event.get(k, 0)) for k in ("join", "work", "part", "pull")}
    raise AssertionError(f"no push.messages log line under {out / 'logs'}")


def tails(out: Path, n: int = 30) -> str:
    parts = []
    for p in sorted((out / "logs").glob("*.log")):
        lines = p.read_text(errors="replace").splitlines()[-n:]
        parts.append(f"--- {p.name} ---\n" + "\n".join(lines))
    return "\n".join(parts)
