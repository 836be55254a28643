"""Evaluation during a run: due rounds are pinned and evaluated one at a time, elsewhere."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pytest

from dvla.common.config import parse_config
from dvla.eval.schedule import make_round_evaluator

pytestmark = [pytest.mark.lerobot]


def _fake_run(tmp: Path) -> Path:
    run = tmp / "run"
    (run / "logs").mkdir(parents=True)
    rows = [{"round": r} for r in (1, 2, 3, 4)]
    (run / "server").mkdir()
    (run / "server" / "rounds.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    for r in (2, 4):
        d = run / "server" / "checkpoints" / f"round-{r:06d}"
        d.mkdir(parents=True)
        (d / "master.safetensors").write_bytes(f"master {r}".encode())
    for site in ("site-0", "site-1"):
        p = run / "sites" / site / "personal"
        p.mkdir(parents=True)
        (p / "personal.safetensors").write_bytes(site.encode())
    return run


def test_due_rounds_are_pinned_and_run_one_at_a_time(tmp_path: Path) -> None:
    run = _fake_run(tmp_path)
    # A stand-in for decent-vla: records its argv, takes a moment.
    fake = tmp_path / "decent-vla"
    fake.write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "calls.txt"}\nsleep 0.2\n')
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    exp = parse_config(
        {
            "name": "x",
            "backend": {"name": "lerobot", "policy": "smolvla", "pretrained": "p"},
            "data": {"repo_id": "d"},
            "eval": {"every_n_rounds": 2, "personalized": True},
        }
    )
    ev = make_round_evaluator(exp, run, ["site-0", "site-1"])
    assert ev is not None
    ev.bin = str(fake)
    assert ev.poll() == [2, 4]
    assert ev.pending() == 4  # 2 rounds x 2 sites, one running
    # Pinned: the server may prune its checkpoint now; the evaluation still has it.
    pinned = run / "eval" / "round-2" / "master.safetensors"
    assert pinned.read_bytes() == b"master 2"
    assert (
        os.stat(pinned).st_ino
        == os.stat(run / "server" / "checkpoints" / "round-000002" / "master.safetensors").st_ino
    )
    assert (run / "eval" / "round-4" / "site-1" / "personal" / "personal.safetensors").is_file()
    assert ev.poll() == []  # nothing new is due
    notes: list[str] = []
    ev.drain(notes.append, poll_s=0.05)
    calls = (tmp_path / "calls.txt").read_text().splitlines()
    assert calls == [
        f"eval {run} --round {r} --quiet --site {s}" for r in (2, 4) for s in ("site-0", "site-1")
    ]
    assert notes and not ev.failed


def test_no_evaluator_without_every_n_rounds() -> None:
    exp = parse_config(
        {
            "name": "x",
            "backend": {"name": "lerobot", "policy": "smolvla", "pretrained": "p"},
            "data": {"repo_id": "d"},
        }
    )
    assert make_round_evaluator(exp, Path("."), []) is None
