"""A strategy plugin from its own distribution, run from YAML by `decent-vla run`: a real
dvla-server and two dvla-client processes fold with Krum (examples/plugins/krum, which
`make test` installs), and the run records the plugin's distribution and version."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from dvla.client.backends.numpy_backend import initial_scope, local_update, site_targets
from dvla.common.config import load_config
from dvla.common.safetensors_flat import read_flat
from dvla.common.tensors import Manifest, TensorSpec
from tests.loopback.test_federation import _bf16
from tests.procs import decent_vla

pytestmark = pytest.mark.loopback

ROOT = Path(__file__).resolve().parents[2]
KRUM_YAML = ROOT / "examples" / "plugins" / "krum" / "krum.yaml"
SITES = ("site-0", "site-1")
KRUM = {"kind": "strategy", "name": "krum", "distribution": "dvla-krum", "version": "0.1.0"}


def _expected_krum_master(config: Path) -> dict[str, np.ndarray]:
    """Krum with f = 0 and 2 sites: each scores the distance to the other, a tie, which
    goes to the first in site-id order; the master takes site-0's bf16 delta each round."""
    exp = load_config(config)
    cfg = exp.backend
    master = initial_scope(cfg)
    for _ in range(exp.fl.rounds):
        glob = {k: _bf16(v) for k, v in master.items()}
        local = local_update(glob, site_targets(cfg, SITES[0]), cfg.lr, exp.fl.local_steps)
        master = {k: master[k] + _bf16(local[k] - glob[k]) for k in master}
    return master


def test_krum_from_its_own_distribution_runs_through_the_daemons(tmp_path: Path) -> None:
    config = tmp_path / "krum.yaml"
    shutil.copy(KRUM_YAML, config)
    out = tmp_path / "run"
    r = decent_vla("run", str(config), "--out", str(out))
    logs = "\n".join(p.read_text()[-2000:] for p in (out / "logs").glob("*.log"))
    assert r.returncode == 0, r.stderr[-3000:] + logs

    exp = load_config(config)
    manifest = Manifest.of(
        TensorSpec(k, tuple(v.shape), "float32") for k, v in initial_scope(exp.backend).items()
    )
    last = out / "server" / "checkpoints" / f"round-{exp.fl.rounds:06d}"
    flat = read_flat(last / "master.safetensors", manifest)
    want = _expected_krum_master(config)
    for spec, a, b in manifest.offsets():
        np.testing.assert_allclose(flat[a:b].reshape(spec.shape), want[spec.name], atol=2e-6)

    rows = [json.loads(line) for line in (out / "server" / "rounds.jsonl").read_text().splitlines()]
    assert [row["round"] for row in rows] == [1, 2]
    assert all(KRUM in row["plugins"] for row in rows)
    recorded = json.loads((out / "plugins.json").read_text())
    assert KRUM in recorded
    assert {p["kind"] for p in recorded} == {"strategy", "policy", "codec", "runtime"}
    server_log = (out / "logs" / "server.log").read_text()
    assert server_log.count("krum.selected") == 2


def test_a_site_without_the_plugin_cannot_read_the_experiment(tmp_path: Path) -> None:
    """What a site without dvla-krum sees: the schema of its own plugins, naming them."""
    data = yaml.safe_load(KRUM_YAML.read_text())
    data["fl"]["strategy"]["name"] = "krum2"
    config = tmp_path / "krum2.yaml"
    config.write_text(yaml.safe_dump(data))
    r = decent_vla("run", str(config), "--dry-run")
    assert r.returncode == 2
    assert "fl.strategy: unknown name 'krum2'; valid names: fedadagrad" in r.stderr
    assert "krum, median" in r.stderr
