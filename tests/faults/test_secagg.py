"""Secure aggregation against real processes: a site SIGKILLed after its masked input is
in (a third of the round's sites) and a site that lies at unmasking. Three site daemons
(one more than the loopback tests' usual two): a third of two sites is none.

While the stopped site holds the round in its unmasking, the server's spools hold every
input of the round: they are scanned for each site's update, as the bf16 it would have
sent in the clear and as its fixed-point encoding, and hold neither."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from dvla.client.backend import TrainPlan
from dvla.client.backends.numpy_backend import NumpyBackend, initial_scope
from dvla.common import exitcodes
from dvla.common.config import load_config
from dvla.common.masked_codec import MASKED
from dvla.common.secagg import FixedPoint
from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits, flatten_f32, unflatten
from tests.faults import harness as h
from tests.procs import Proc, start_client

pytestmark = pytest.mark.loopback
SHAPES = [[256, 128], [128], [64, 256]]
LEASE_S = 2.0
MAX_ABS = 4.0
SITES = ["site-0", "site-1", "site-2"]


def _config(tmp: Path, rounds: int, min_sites: int, lease_s: float = LEASE_S) -> Path:
    path = h.config(
        tmp,
        rounds,
        num_clients=3,
        shapes=SHAPES,
        chunk=16384,
        fl={"min_sites": min_sites},
        server={"lease_s": lease_s, "done_grace_s": 3},
    )
    cfg = yaml.safe_load(path.read_text())
    cfg["privacy"] = {"secure_aggregation": {"max_abs": MAX_ABS, "unmask_timeout_s": 60}}
    path.write_text(yaml.safe_dump(cfg))
    return path


def _start(lab: h.Lab, faults: dict[str, str]) -> dict[str, Proc]:
    lab.start_server()
    sites = {}
    for s in SITES:
        env = {"DVLA_FAULT_SECAGG": faults.get(s, "")}
        p = start_client(lab.address, s, lab.tmp / s, lab.tmp, env=env)
        lab.procs.append(p)
        sites[s] = p
    return sites


def _stop(lab: h.Lab) -> None:
    """Whatever of the test's processes still runs (a stopped site included) is killed."""
    lab.close()
    for p in lab.procs:
        if p.alive():
            os.kill(p.popen.pid, signal.SIGKILL)


def _stopped(p: Proc) -> bool:
    stat = Path(f"/proc/{p.popen.pid}/stat").read_text()
    return stat.rsplit(")", 1)[1].split()[0] == "T"


def _round1_deltas(config: Path) -> dict[str, np.ndarray]:
    """Each site's round-1 delta as it would travel in the clear (bf16, as float32),
    replayed here with the sites' own backend."""
    exp = load_config(config)
    cfg = exp.backend.model_copy(update={"step_time_s": 0.0})
    manifest = NumpyBackend(cfg, site_id="x").manifest()
    glob = bf16_bits_to_f32(f32_to_bf16_bits(flatten_f32(manifest, initial_scope(cfg))))
    out = {}
    for s in SITES:
        b = NumpyBackend(cfg, site_id=s)
        b.set_scope(unflatten(manifest, glob))
        delta = flatten_f32(manifest, b.train(TrainPlan(1, exp.fl.local_steps, {})).delta)
        out[s] = bf16_bits_to_f32(f32_to_bf16_bits(delta))
    return out


def _round1_updates(config: Path, weights: dict[str, float], fp: FixedPoint) -> list[bytes]:
    """Each site's round-1 update as bf16 bytes and as its fixed-point encoding."""
    out = []
    for s, delta in _round1_deltas(config).items():
        enc = np.empty(delta.size, np.uint32)
        fp.encode(delta, weights[s], enc)
        out += [f32_to_bf16_bits(delta).tobytes(), enc.tobytes()]
    return out


def _windows(blob: bytes, n: int = 16, size: int = 32) -> list[bytes]:
    step = max(1, (len(blob) - size) // n)
    return [blob[i : i + size] for i in range(0, len(blob) - size, step)][:n]


def _holds_any(files: list[Path], windows: list[bytes]) -> bool:
    return any(w in f.read_bytes() for f in files for w in windows)


def _rows(lab: h.Lab) -> list[dict[str, Any]]:
    return h.round_rows(lab.state)


def _within_step(lab: h.Lab, config: Path, fp: FixedPoint) -> None:
    """Round 1's master is plain FedAvg's (replayed) within the sum's quantization, K x
    step / 2, plus the float32 rounding of plain FedAvg's own weighted sum (a few ulps of
    the terms it adds)."""
    ref = h.reference_master(config, [SITES])
    got = h.read_master(lab.state, 1, config)
    deltas = _round1_deltas(config)
    terms = np.abs(ref) + sum(np.abs(d) for d in deltas.values())
    bound = len(SITES) * fp.step / 2 + 2 * len(SITES) * np.spacing(terms)
    assert np.all(np.abs(got - ref) <= bound)


def test_a_site_killed_after_its_masked_upload_is_unmasked_around(tmp_path: Path) -> None:
    cfg = _config(tmp_path, rounds=1, min_sites=3)
    lab = h.Lab(tmp_path, [], cfg)
    try:
        sites = _start(lab, {"site-2": "stop"})
        # site-2 stopped itself when asked to unmask: its masked input is in, and the
        # server waits on its reveal with every input of round 1 spooled.
        h.wait_for(lambda: _stopped(sites["site-2"]), 120, "site-2 asked to unmask", lab.procs)
        round_dir = lab.state / "uploads" / "round-000001"
        roster = json.loads((round_dir / "secagg-roster.json").read_text())
        weights = dict(zip(roster["site_ids"], roster["weights"], strict=True))
        fp = FixedPoint.choose(MAX_ABS, 3)
        spools = [p for p in (lab.state / "uploads").rglob("*") if p.is_file()]
        masked = [p for p in spools if p.stat().st_size >= 4 * sum(np.prod(s) for s in SHAPES)]
        assert len(masked) == 3, sorted(str(p) for p in spools)
        updates = _round1_updates(cfg, weights, fp)
        windows = [w for u in updates for w in _windows(u)]
        control = tmp_path / "control.bin"
        control.write_bytes(b"x" * 100 + updates[1] + b"y")
        assert _holds_any([control], windows)  # the scan finds an update where one is
        assert not _holds_any(spools, windows)
        h.sigkill(sites["site-2"])  # a real SIGKILL, after its masked input
        h.finish([sites["site-0"], sites["site-1"], lab.server])
    finally:
        _stop(lab)
    (r1,) = _rows(lab)
    sa1 = r1["secure_aggregation"]
    assert sa1["unmasked"] and sa1["inputs"] == SITES and sa1["dropped"] == []
    assert sa1["unresponsive"] == ["site-2"] and sa1["answered"] == ["site-0", "site-1"]
    # Round 1 folded all three inputs, site-2's unmasked by the others' shares.
    _within_step(lab, cfg, fp)


def test_a_site_that_lies_at_unmasking_is_refused(tmp_path: Path) -> None:
    cfg = _config(tmp_path, rounds=1, min_sites=3)
    lab = h.Lab(tmp_path, [], cfg)
    try:
        sites = _start(lab, {"site-1": "lie"})
        h.finish([sites["site-0"], sites["site-2"], lab.server])
        assert sites["site-1"].wait(timeout=60) == exitcodes.REFUSED
        assert "the commitment does not match" in sites["site-1"].tail(40)
    finally:
        _stop(lab)
    (row,) = _rows(lab)
    sa = row["secure_aggregation"]
    assert sa["unmasked"] and list(sa["liars"]) == ["site-1"]
    assert sa["answered"] == ["site-0", "site-2"]
    metrics = h.prom(lab.state / "metrics.prom")
    assert metrics['dvla_server_updates_rejected_total{reason="secagg_lie"}'] == 1
    _within_step(lab, cfg, FixedPoint.choose(MAX_ABS, 3))


def test_a_masked_upload_cut_by_a_sigkill_resumes_from_the_spool(tmp_path: Path) -> None:
    cfg = _config(tmp_path, rounds=1, min_sites=3)
    masked_bytes = MASKED.stream_bytes(sum(int(np.prod(s)) for s in SHAPES))
    lab = h.Lab(tmp_path, [], cfg)
    try:
        lab.start_server()
        a = lab.start_site("site-0")
        c = lab.start_site("site-2")
        px = lab.proxy("site-1")
        px.stall_after("up", 6_000 + masked_bytes // 3)  # inside round 1's masked upload
        b = lab.start_site("site-1", via=px.address)
        px.wait_fired(60)
        meta = tmp_path / "site-1" / "spool" / "round-000001.delta.json"
        h.wait_for(meta.exists, 30, "site-1's spooled masked delta", lab.procs)
        h.sigkill(b)
        px.reset()
        cut = h.wait_for(
            lambda: h.events(lab.server, "upload.interrupted"),
            30,
            "the server to see site-1's upload break",
            [lab.server],
        )
        b2 = lab.start_site("site-1")  # on its --state-dir: the masked spool is there
        h.finish([a, c, b2, lab.server])
        # Re-sent from the spool from the server's chunk on, not retrained: the same
        # masked words under the same round's masks.
        resumed = h.events(b2, "upload.resume")
        assert resumed and "spool" in resumed[0]["reason"], resumed
        assert resumed[0]["from_chunk"] == cut[0]["committed_chunks"] > 0, (resumed, cut)
    finally:
        _stop(lab)
    (row,) = _rows(lab)
    assert row["secure_aggregation"]["unmasked"]
    assert row["secure_aggregation"]["answered"] == SITES
    _within_step(lab, cfg, FixedPoint.choose(MAX_ABS, 3))


def test_a_server_killed_while_unmasking_unmasks_after_its_restart(tmp_path: Path) -> None:
    # A lease far past the sites' reconnect backoff: a restarted server counts a site that
    # is not back within it as lost. Every site comes back here, so nobody waits it out.
    cfg = _config(tmp_path, rounds=1, min_sites=3, lease_s=30.0)
    lab = h.Lab(tmp_path, [], cfg)
    try:
        sites = _start(lab, {"site-2": "stop"})
        h.wait_for(lambda: _stopped(sites["site-2"]), 120, "site-2 asked to unmask", lab.procs)
        h.sigkill(lab.server)  # mid-unmasking: the round's inputs and shares are spooled
        os.kill(sites["site-2"].popen.pid, signal.SIGCONT)  # its reveal finds no server
        lab.start_server()
        h.finish([*sites.values(), lab.server])
    finally:
        _stop(lab)
    (row,) = _rows(lab)
    sa = row["secure_aggregation"]
    assert sa["unmasked"] and sa["inputs"] == SITES and sa["answered"] == SITES
    _within_step(lab, cfg, FixedPoint.choose(MAX_ABS, 3))
