"""Live progress of a run on the terminal, read from the daemons' own metrics and logs."""

from __future__ import annotations

import json
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

from dvla.common.config import ExperimentConfig
from dvla.common.state_layout import StateLayout
from dvla.experiment.plan import human_bytes


def scrape(address: str, timeout_s: float = 1.0) -> dict[str, float]:
    try:
        with urllib.request.urlopen(f"http://{address}/metrics", timeout=timeout_s) as r:
            text = r.read().decode()
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            k, _, v = line.rpartition(" ")
            try:
                out[k] = float(v)
            except ValueError:
                continue
    return out


class Progress:
    def __init__(self, exp: ExperimentConfig, out: Path, stream: Any = None) -> None:
        self.exp = exp
        self.rounds_path = StateLayout(out / "server").rounds_jsonl
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.monotonic()
        self.printed = 0
        self.first_round_at: float | None = None

    def note(self, msg: str) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K")
        self.stream.write(msg + "\n")
        self.stream.flush()

    def _rows(self) -> list[dict[str, Any]]:
        try:
            text = self.rounds_path.read_text()
        except OSError:
            return []
        rows = []
        for line in text.splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                continue
        return rows

    def update(self, server: Any, sites: list[Any], final: bool = False) -> None:
        rows = self._rows()
        for r in rows[self.printed :]:
            loss = r.get("train_loss")
            self.note(
                f"round {r['round']:>4}/{self.exp.fl.rounds}  sites {r['num_sites']}  "
                f"train_loss {loss if loss is None else f'{loss:.4f}'}  "
                f"up {human_bytes(r['bytes_up_wire'])}  "
                f"down {human_bytes(r['bytes_down_wire'])}  "
                f"{r.get('duration_s', 0):.2f} s"
            )
        self.printed = len(rows)
        if not self.tty or final:
            return
        m = scrape(server.ready.get("metrics_address", "")) if server.alive() else {}
        current = int(m.get("dvla_server_round", len(rows)))
        if current and self.first_round_at is None:
            self.first_round_at = time.monotonic() - self.t0
        states = []
        for s in sites:
            sm = scrape(s.ready.get("metrics_address", "")) if s.alive() else {}
            state = "done" if not s.alive() else f"r{int(sm.get('dvla_client_round', 0))}"
            states.append(f"{s.name}:{state}")
        elapsed = time.monotonic() - self.t0
        eta = ""
        if rows:
            per = sum(r.get("duration_s", 0) for r in rows) / len(rows)
            eta = f"  ~{per * (self.exp.fl.rounds - len(rows)):.0f} s left"
        self.stream.write(
            f"\r\x1b[2K[{elapsed:6.1f} s] round {current}/{self.exp.fl.rounds}"
            f"  {' '.join(states)}{eta}"
        )
        self.stream.flush()


class StepLine:
    """One line for a long step: its counter redrawn in place on a terminal, then its time.

    Off a terminal only the opening and the closing line are written (a log, not a
    redraw). ``with StepLine("building X", "episodes") as step: ... step.update(3, 16)``.
    """

    def __init__(self, what: str, unit: str = "", stream: Any = None) -> None:
        self.what, self.unit = what, unit
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.monotonic()
        self.count = ""

    def __enter__(self) -> StepLine:
        self.stream.write(f"{self.what} ..." + ("" if self.tty else "\n"))
        self.stream.flush()
        return self

    def update(self, done: int, total: int) -> None:
        self.count = f" {done}/{total} {self.unit}".rstrip()
        if self.tty:
            self.stream.write(f"\r\x1b[2K{self.what} ...{self.count}")
            self.stream.flush()

    def __exit__(self, exc_type: object, *_: object) -> None:
        outcome = "failed" if exc_type is not None else "done"
        head = f"\r\x1b[2K{self.what} ...{self.count} " if self.tty else f"{self.what}: "
        self.stream.write(f"{head}{outcome} in {time.monotonic() - self.t0:.1f} s\n")
        self.stream.flush()
