"""Per-round metrics, appended as JSON lines and CSV rows under the state directory."""

from __future__ import annotations

import csv
import io
import json
from typing import Any

from dvla.common.state_layout import StateLayout

CSV_FIELDS = (
    "round",
    "num_sites",
    "train_loss",
    "val_loss",
    "bytes_up_raw",
    "bytes_up_wire",
    "bytes_down_raw",
    "bytes_down_wire",
    "duration_s",
    "aggregation_s",
    "pool_size",
    "quorum",
)


class RoundLog:
    def __init__(self, layout: StateLayout) -> None:
        self.jsonl = layout.rounds_jsonl
        self.csv = layout.rounds_csv

    def read(self) -> list[dict[str, Any]]:
        if not self.jsonl.exists():
            return []
        out = []
        for line in self.jsonl.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                continue  # a torn last line from a crash mid-append
        return out

    def append(self, row: dict[str, Any]) -> None:
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row, sort_keys=True) + "\n")
        self._write_csv(self.read())

    def reconcile(self, completed: int, last_row: dict[str, Any] | None) -> None:
        """After a restart: drop rows past the checkpoint, restore the checkpoint's own row."""
        rows = [r for r in self.read() if r.get("round", 0) <= completed]
        if last_row and not any(r.get("round") == last_row.get("round") for r in rows):
            rows.append(last_row)
        self.jsonl.parent.mkdir(parents=True, exist_ok=True)
        self.jsonl.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))
        self._write_csv(rows)

    def _write_csv(self, rows: list[dict[str, Any]]) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
        self.csv.write_text(buf.getvalue())
