"""`decent-vla run` whose real server exits 2 exits 2, with the server's own line."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from tests.procs import BIN, child_env

pytestmark = pytest.mark.loopback
ROOT = Path(__file__).resolve().parents[2]


def test_the_server_s_exit_2_is_the_run_s_in_one_line(tmp_path: Path) -> None:
    config = tmp_path / "exp.yaml"
    shutil.copy(ROOT / "configs" / "tests" / "numpy_2sites.yaml", config)
    out = tmp_path / "run"
    # A local run's daemons talk plaintext: off loopback the server refuses to start.
    r = subprocess.run(
        [str(BIN / "decent-vla"), "run", str(config), "--out", str(out), "--listen", "0.0.0.0:0"],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [
        "decent-vla run: server exited with code 2: dvla-server: refusing plaintext on the "
        "non-loopback address '0.0.0.0': use --tls-dir DIR, or add --insecure-remote to "
        f"force it (logs in {out / 'logs'})"
    ]
    assert r.stdout.startswith("experiment   numpy_2sites")  # the plan, as before
    assert not (out / "summary.json").exists()
