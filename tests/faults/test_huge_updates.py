"""Finite but huge updates against a real dvla-server (issue 25, item 1): a site with a
valid session uploads the largest finite bf16 (3.39e38) or 1e20 in every element. The
master of every round stays finite, the site is named in rounds.jsonl and in the
metrics, and the federation finishes.

The sites here are wire sites (tests/faults/wire.py) but where a real dvla-client is
the honest one: one uploading 0.01 is the issue's own reproduction, and a dvla-client
trained on a poisoned global would itself diverge (its loss overflows) for reasons that
are no part of what the server must guarantee.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvla.client.backends.numpy_backend import NumpyBackend
from dvla.common.config import load_config
from dvla.v1 import federation_pb2 as pb
from tests.faults import harness as h
from tests.faults.wire import Experiment, WireSite

pytestmark = pytest.mark.loopback
ROUNDS = 3
BF16_MAX = float(np.uint32(0x7F7F0000).view(np.float32))  # 3.3895e38
EXCLUDED = "dvla_server_updates_excluded_total"


def _plan(w: WireSite, after: int) -> pb.WaitRoundResponse:
    """The next action past round ``after`` (WaitRound long-polls; WAIT: ask again)."""
    for _ in range(20):
        resp = w.wait(after=after, max_wait=10)
        if resp.action != pb.ROUND_ACTION_WAIT:
            return resp
    raise AssertionError(f"{w.site_id}: no round after {after} within 200 s")


def _seed(lab: h.Lab, cfg: Path, sites: list[str]) -> list[WireSite]:
    """Wire sites registered, the first one seeding the initial global."""
    x = Experiment(cfg)
    ws = [WireSite(lab.address, s, x) for s in sites]
    assert ws[0].register().upload_initial
    for w in ws[1:]:
        w.register()
    assert _plan(ws[0], 0).action == pb.ROUND_ACTION_UPLOAD_INITIAL
    assert ws[0].upload_initial().committed
    return ws


def _play(ws: list[WireSite], values: dict[str, float], samples: int) -> None:
    for r in range(1, ROUNDS + 1):
        for w in ws:
            plan = _plan(w, r - 1)
            assert plan.action == pb.ROUND_ACTION_TRAIN and plan.plan.round == r
            msgs = w.delta_messages(r, values[w.site_id], samples=samples)
            assert w.upload(msgs).committed


def _done(ws: list[WireSite]) -> None:
    for w in ws:
        assert _plan(w, ROUNDS).action == pb.ROUND_ACTION_DONE
        w.close()


def _metrics_once_done(lab: h.Lab) -> dict[str, float]:
    """The server's metrics once the last round is checkpointed (it stays up until its
    wire sites are told they are done)."""
    return h.wait_for(
        lambda: (m := lab.metrics())["dvla_server_rounds_completed_total"] == ROUNDS and m,
        60,
        "the last round checkpointed",
        lab.procs,
    )


def _check_rounds(
    lab: h.Lab, cfg: Path, want: dict[int, dict[str, str]]
) -> dict[int, dict[str, Any]]:
    """Every round's master is finite; rounds.jsonl names what ``want`` says (round ->
    {site: reason}); the metrics count it. The last master, read back."""
    for r in range(ROUNDS + 1):
        assert np.isfinite(h.read_master(lab.state, r, cfg)).all(), f"round {r}'s master"
    rows = {row["round"]: row for row in h.round_rows(lab.state)}
    assert sorted(rows) == list(range(1, ROUNDS + 1))
    for r, row in rows.items():
        got = {s: e["reason"] for s, e in row.get("excluded", {}).items()}
        assert got == want.get(r, {}), (r, row)
        assert not set(got) & set(row["sites"]) and row["num_sites"] == len(row["sites"])
    return rows


def _counts(metrics: dict[str, float]) -> dict[tuple[str, str], float]:
    out = {}
    for k, v in metrics.items():
        if k.startswith(EXCLUDED + "{"):
            labels = dict(p.split("=") for p in k[len(EXCLUDED) + 1 : -1].split(","))
            out[(labels["site"].strip('"'), labels["reason"].strip('"'))] = v
    return out


def test_a_finite_huge_update_is_left_out_and_the_honest_site_alone_folds(
    tmp_path: Path, procs: list, fault_report
) -> None:
    """Defaults: the norm bound (fl.max_update_norm_ratio) refuses 3.39e38 before any fold."""
    row = fault_report.row("finite huge update (3.39e38) from one site, every round")
    cfg = h.config(tmp_path, ROUNDS)
    lab = h.Lab(tmp_path, procs, cfg)
    lab.start_server()
    (w,) = _seed(lab, cfg, ["hostile"])
    site = lab.start_site("site-0")
    samples = NumpyBackend(load_config(cfg).backend, site_id="site-0").num_train_samples()
    for r in range(1, ROUNDS + 1):
        assert _plan(w, r - 1).plan.round == r
        assert w.upload(w.delta_messages(r, BF16_MAX, samples=samples)).committed
        row.injected += 1
    metrics = _metrics_once_done(lab)
    _done([w])
    h.finish([site, lab.server])
    _check_rounds(lab, cfg, {r: {"hostile": "update_norm"} for r in range(1, ROUNDS + 1)})
    assert _counts(metrics) == {("hostile", "update_norm"): ROUNDS}
    ref = h.reference_master(cfg, [["site-0"]] * ROUNDS)
    equal = h.bit_equal(ref, h.read_master(lab.state, ROUNDS, cfg))
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.equal_clean = "yes (site-0 alone)" if equal else "no"
    assert equal and row.rounds_lost == 0
    row.survived = True


def test_the_issue_reproduction_without_the_bound_refuses_the_overflowing_fold(
    tmp_path: Path, procs: list, fault_report
) -> None:
    """fl.max_update_norm_ratio off: rounds 1 and 2 fold the finite poison (1.7e38, then
    3.39e38), round 3's fold would be Inf: refused, the master put back from round 2's
    checkpoint, folded again without the site."""
    row = fault_report.row("3.39e38 from one site, norm bound off (fold overflows in round 3)")
    cfg = h.config(tmp_path, ROUNDS, fl={"max_update_norm_ratio": None})
    lab = h.Lab(tmp_path, procs, cfg)
    lab.start_server()
    values = {"hostile": BF16_MAX, "honest": 0.01}
    ws = _seed(lab, cfg, sorted(values))
    _play(ws, values, samples=10)
    row.injected = ROUNDS
    metrics = _metrics_once_done(lab)
    _done(ws)
    h.finish([lab.server])
    rows = _check_rounds(lab, cfg, {3: {"hostile": "nonfinite_fold"}})
    assert rows[3]["sites"].keys() == {"honest"}
    assert _counts(metrics) == {("hostile", "nonfinite_fold"): 1}
    restored = h.events(lab.server, "round.master_restored")
    assert [e["from_round"] for e in restored] == [2]
    both = [["honest", "hostile"]] * 2
    constant = {s: (v, 10.0) for s, v in values.items()}
    ref = h.reference_master(cfg, [*both, ["honest"]], constant)
    master = h.read_master(lab.state, ROUNDS, cfg)
    assert float(np.abs(h.read_master(lab.state, 2, cfg)).max()) > 3e38  # the issue's round 2
    equal = h.bit_equal(ref, master)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.equal_clean = "yes (round 3 without it)" if equal else "no"
    assert equal and row.rounds_lost == 0
    row.survived = True


def test_an_update_of_1e20_is_scaled_by_the_clip_not_dropped(
    tmp_path: Path, procs: list, fault_report
) -> None:
    row = fault_report.row("update of 1e20 under clip_update_norm 1.0 (bound off)")
    fl = {"clip_update_norm": 1.0, "max_update_norm_ratio": None}
    cfg = h.config(tmp_path, ROUNDS, fl=fl)
    lab = h.Lab(tmp_path, procs, cfg)
    lab.start_server()
    values = {"hostile": 1e20, "honest": 0.01}
    ws = _seed(lab, cfg, sorted(values))
    _play(ws, values, samples=10)
    row.injected = ROUNDS
    _done(ws)
    h.finish([lab.server])
    _check_rounds(lab, cfg, {})
    constant = {s: (v, 10.0) for s, v in values.items()}
    master = h.read_master(lab.state, ROUNDS, cfg)
    ref = h.reference_master(cfg, [sorted(values)] * ROUNDS, constant)
    # Both clipped to norm 1 (0.01 in every element has norm 10), weighted 1/2 each: a
    # round adds 1/sqrt(numel) per element, half of that were the 1e20 update dropped.
    gained = (master - h.read_master(lab.state, 0, cfg)).astype(np.float64)
    assert np.allclose(gained, ROUNDS / np.sqrt(master.size), rtol=1e-2)
    equal = h.bit_equal(ref, master)
    row.rounds_lost = h.rounds_lost(lab.state, ROUNDS)
    row.equal_clean = "yes (its clipped share)" if equal else "no"
    assert equal and row.rounds_lost == 0
    row.survived = True
