"""Strategy plugins from their own distributions, run from YAML by `decent-vla run`: a
real dvla-server and two dvla-client processes fold with Krum (server only) and with
SCAFFOLD (a site part too), both under examples/plugins (which `make test` installs); the
final master is recomputed here, and the run records the plugins' versions."""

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
SCAFFOLD_YAML = ROOT / "examples" / "plugins" / "scaffold" / "scaffold.yaml"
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


def _run(tmp: Path, yaml_file: Path) -> tuple[Path, Path]:
    config = tmp / yaml_file.name
    shutil.copy(yaml_file, config)
    out = tmp / "run"
    r = decent_vla("run", str(config), "--out", str(out))
    logs = "\n".join(p.read_text()[-2000:] for p in (out / "logs").glob("*.log"))
    assert r.returncode == 0, r.stderr[-3000:] + logs
    return config, out


def _final_master(out: Path, manifest: Manifest, rounds: int) -> dict[str, np.ndarray]:
    last = out / "server" / "checkpoints" / f"round-{rounds:06d}"
    flat = read_flat(last / "master.safetensors", manifest)
    return {spec.name: flat[a:b].reshape(spec.shape) for spec, a, b in manifest.offsets()}


def test_krum_from_its_own_distribution_runs_through_the_daemons(tmp_path: Path) -> None:
    config, out = _run(tmp_path, KRUM_YAML)
    exp = load_config(config)
    manifest = Manifest.of(
        TensorSpec(k, tuple(v.shape), "float32") for k, v in initial_scope(exp.backend).items()
    )
    got = _final_master(out, manifest, exp.fl.rounds)
    want = _expected_krum_master(config)
    for name, value in want.items():
        np.testing.assert_allclose(got[name], value, atol=2e-6)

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


def _expected_scaffold(config: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """SCAFFOLD option II with both sites every round (|S| = N), through the wire as the
    daemons run it: x and c broadcast in bf16, dy and dc uploaded in bf16, the fold
    weighted by the sites' samples; c_i kept in float32 at each site. The final master
    [x ; c], and site-0's c_i."""
    from dvla.client.backends.numpy_backend import NumpyBackend

    exp = load_config(config)
    cfg, k = exp.backend, exp.fl.local_steps
    # In float32 as the server folds (its weights too): c feeds back into each step, so a
    # master a rounding apart would round the next broadcast apart.
    x = initial_scope(cfg)
    c = {n: np.zeros_like(v) for n, v in x.items()}
    ci = {s: {n: np.zeros(v.shape, np.float32) for n, v in x.items()} for s in SITES}
    samples = [NumpyBackend(cfg, site_id=s).num_train_samples() for s in SITES]
    weights = np.array([n / float(sum(samples)) for n in samples], dtype=np.float32)
    for _ in range(exp.fl.rounds):
        gx = {n: _bf16(v) for n, v in x.items()}
        gc = {n: _bf16(v) for n, v in c.items()}
        mx = {n: np.zeros_like(v) for n, v in x.items()}
        mc = {n: np.zeros_like(v) for n, v in x.items()}
        for s, w in zip(SITES, weights, strict=True):
            corr = {n: gc[n] - ci[s][n] for n in gx}
            y = local_update(gx, site_targets(cfg, s), cfg.lr, k, correction=corr)
            for n in gx:
                dy = y[n] - gx[n]
                dc = -gc[n] - dy * np.float32(1 / (cfg.lr * k))
                ci[s][n] = ci[s][n] + dc
                mx[n] += w * _bf16(dy)
                mc[n] += w * _bf16(dc)
        for n in x:
            x[n] = x[n] + mx[n]
            c[n] = c[n] + mc[n] * np.float32(1.0)  # |S| / N = 1
    return x | {f"scaffold.c.{n}": v for n, v in c.items()}, ci[SITES[0]]


def test_scaffold_with_its_site_part_runs_through_the_daemons(tmp_path: Path) -> None:
    from dvla_scaffold import control_scope
    from safetensors.numpy import load_file

    config, out = _run(tmp_path, SCAFFOLD_YAML)
    exp = load_config(config)
    model = Manifest.of(
        TensorSpec(k, tuple(v.shape), "float32") for k, v in initial_scope(exp.backend).items()
    )
    got = _final_master(out, control_scope(model), exp.fl.rounds)
    want, ci = _expected_scaffold(config)
    assert set(got) == set(want)
    for name, value in want.items():
        np.testing.assert_allclose(got[name], value, rtol=1e-5, atol=1e-5, err_msg=name)
    assert any(np.abs(v).max() > 0.1 for n, v in got.items() if n.startswith("scaffold.c."))
    # The site's control variates, as it keeps them in its state directory.
    stored = load_file(out / "sites" / SITES[0] / "scaffold" / "c_i.safetensors")
    for name, value in ci.items():
        np.testing.assert_allclose(stored[name], value, rtol=1e-5, atol=1e-5)
    rows = [json.loads(line) for line in (out / "server" / "rounds.jsonl").read_text().splitlines()]
    scaffold = {"kind": "strategy", "name": "scaffold", "distribution": "dvla-scaffold"}
    assert all(any(scaffold.items() <= p.items() for p in row["plugins"]) for row in rows)
