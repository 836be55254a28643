"""`decent-vla run` end to end: run directory, interruption and --resume."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from tests.procs import BIN, child_env

pytestmark = pytest.mark.loopback


def _config(tmp: Path, rounds: int = 4, step_time_s: float = 0.0) -> Path:
    cfg = {
        "name": "run-test",
        "backend": {"name": "numpy", "shapes": [[100, 30], [30]], "step_time_s": step_time_s},
        "data": {"partitioning": {"num_clients": 2}},
        "fl": {"rounds": rounds, "local_steps": 2},
        "transfer": {"chunk_size_bytes": 4096},
        "server": {"done_grace_s": 10},
    }
    p = tmp / "exp.yaml"
    p.write_text(yaml.safe_dump(cfg))
    return p


def _run(*args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(BIN / "decent-vla"), "run", *args],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=timeout,
    )


def test_run_writes_the_run_directory(tmp_path: Path) -> None:
    config = _config(tmp_path)
    out = tmp_path / "runs" / "a"
    r = _run(str(config), "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "round    4/4" in r.stderr
    assert (out / "config.sha256").read_text().strip() == __import__(
        "dvla.common.config", fromlist=["x"]
    ).load_config(config).config_hash()
    assert (out / "config.yaml").exists()
    rows = (out / "server" / "rounds.jsonl").read_text().splitlines()
    assert len(rows) == 4
    csv = (out / "server" / "rounds.csv").read_text().splitlines()
    assert csv[0].startswith("round,num_sites,train_loss") and len(csv) == 5
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] and summary["rounds_completed"] == 4
    assert summary["bytes_up_wire"] == sum(json.loads(x)["bytes_up_wire"] for x in rows)
    assert (out / "server" / "checkpoints" / "round-000004" / "master.safetensors").exists()
    again = _run(str(config), "--out", str(out))
    assert again.returncode != 0 and "already holds a run; pass --resume" in again.stderr


def test_dry_run_prints_the_plan(tmp_path: Path) -> None:
    r = _run(str(_config(tmp_path)), "--dry-run")
    assert r.returncode == 0, r.stderr
    assert "2 site(s), 4 rounds x 2 local steps, strategy fedavg" in r.stdout
    assert "3,030 parameters federated" in r.stdout
    assert "6.06 kB bf16 per direction" in r.stdout
    assert "upload       bf16: 2 B x 3,030 parameters = 6,060 B (6.06 kB) per site" in r.stdout
    assert not (tmp_path / "runs").exists()


def test_interrupted_run_resumes_to_the_same_result(tmp_path: Path) -> None:
    clean = tmp_path / "clean"
    assert _run(str(_config(tmp_path, rounds=5)), "--out", str(clean)).returncode == 0
    config = _config(tmp_path, rounds=5, step_time_s=0.1)  # same maths, slower rounds
    out = tmp_path / "interrupted"
    p = subprocess.Popen(
        [str(BIN / "decent-vla"), "run", str(config), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
        # Ctrl-C as a terminal sends it, whatever this process inherited: a suite started
        # in the background of a non-interactive shell ignores SIGINT, and so would the
        # run, which then finished all its rounds and exited 0.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    ckpt = out / "server" / "checkpoints" / "round-000002"
    deadline = time.monotonic() + 90
    while not ckpt.exists():  # a condition with a deadline, not a guess
        assert p.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 3, err[-2000:]
    assert "--resume" in err
    done = (
        json.loads(x)["round"]
        if (x := (out / "server" / "rounds.jsonl").read_text().splitlines()[-1])
        else 0
    )
    assert 2 <= done < 5
    other = tmp_path / "other"
    other.mkdir()
    mismatch = _run(str(_config(other, rounds=6)), "--out", str(out), "--resume")
    assert mismatch.returncode != 0 and "differs from the config" in mismatch.stderr
    r = _run(str(config), "--out", str(out), "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    a = out / "server" / "checkpoints" / "round-000005" / "master.safetensors"
    b = clean / "server" / "checkpoints" / "round-000005" / "master.safetensors"
    assert a.read_bytes() == b.read_bytes()
    rounds = [
        json.loads(x)["round"] for x in (out / "server" / "rounds.jsonl").read_text().splitlines()
    ]
    assert rounds == [1, 2, 3, 4, 5]
