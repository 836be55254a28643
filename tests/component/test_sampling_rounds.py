"""Site sampling end to end, without a network: FederationAPI (server/api.py) and the real
coordinator, four sites of which fl.fraction_fit 0.5 draws two a round, one of them late."""

from __future__ import annotations

import csv
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client import CollectorRegistry

from dvla.common.codec import stream_digest
from dvla.common.config import parse_config
from dvla.common.tensors import f32_to_bf16_bits
from dvla.server.api import FederationAPI
from dvla.server.caller import Caller
from dvla.server.coordinator import Coordinator
from dvla.server.federation import Federation
from dvla.server.metrics import ServerMetrics
from dvla.server.sampling import draw_round
from dvla.server.sites import FederationError
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import (
    base_config,
    initial,
    manifest,
    manifest_pb,
    pinned_scope,
    site_upload,
)

ROUNDS = 3
EARLY = ["site-0", "site-1", "site-2"]
LATE = "site-3"


def _config(seed: int) -> dict[str, Any]:
    cfg = base_config(rounds=ROUNDS, fraction_fit=0.5)  # fl.min_sites left to its default
    cfg["data"]["partitioning"].update(num_clients=4, seed=seed)
    return cfg


def _seed_drawing_the_late_site() -> int:
    """A partitioning seed whose round-2 draw (all four sites live) has the late site:
    the test then shows it is drawn the round after it registered, not only pooled."""
    for seed in range(100):
        if LATE in draw_round(parse_config(_config(seed)), 2, [*EARLY, LATE], ()).sites:
            return seed
    raise AssertionError("no seed draws the late site")


class Sites:
    def __init__(self, api: FederationAPI) -> None:
        self.api = api
        self.tokens: dict[str, str] = {}

    def register(self, site: str) -> pb.RegisterResponse:
        req = pb.RegisterRequest(
            site_id=site,
            software_version="test",
            manifest=manifest_pb(manifest()),
            initial_sha256=stream_digest(initial(), 4096),
            backend="plain",
            supports_proximal=True,
            num_train_samples=10,
        )
        resp = self.api.register(req, Caller(f"test:{site}"))
        self.tokens[site] = resp.session_token
        return resp

    def poll(self, site: str, after: int, max_wait_s: float = 0) -> int:
        req = pb.WaitRoundRequest(
            site_id=site, session_token=self.tokens[site], after_round=after, max_wait_s=max_wait_s
        )
        return int(self.api.wait_round(req, Caller(f"test:{site}")).action)

    def upload(self, site: str, raw: bytes, round: int, kind: str) -> pb.UploadResponse:
        msgs = site_upload(site, self.tokens[site], raw, round=round, kind=kind)
        return self.api.upload(msgs, Caller(f"test:{site}"))


@pytest.fixture
def service(tmp_path: Path) -> Iterator[tuple[Federation, Sites]]:
    fed = Federation(
        parse_config(_config(_seed_drawing_the_late_site())),
        tmp_path / "state",
        ServerMetrics(CollectorRegistry()),
        scope=pinned_scope(),
    )
    coord = threading.Thread(target=Coordinator(fed).run, daemon=True)
    coord.start()
    yield fed, Sites(FederationAPI(fed, "test"))
    fed.stop()
    coord.join(30)


def test_half_the_sites_train_each_round_and_a_late_site_joins_the_next_draw(service) -> None:  # type: ignore[no-untyped-def]
    fed, sites = service
    for s in EARLY:
        sites.register(s)
    assert sites.poll("site-0", 0, 10) == pb.ROUND_ACTION_UPLOAD_INITIAL
    assert sites.upload("site-0", initial().tobytes(), 0, "initial").committed
    delta = f32_to_bf16_bits(np.full(manifest().numel, 0.01, np.float32)).tobytes()
    trained: list[set[str]] = []
    for r in range(1, ROUNDS + 1):
        # Round 1 opens with three of the four sites live: fl.min_sites defaults to the
        # draw (2), not to num_clients (4), which would wait for the fourth.
        fed.wait_open(r, 30, lambda: True, lambda: None)
        live = EARLY if r == 1 else [*EARLY, LATE]
        drawn = {s for s in live if sites.poll(s, r - 1) == pb.ROUND_ACTION_TRAIN}
        assert len(drawn) == 2, (r, drawn)
        if r == 1:
            out = sorted(set(EARLY) - drawn)[0]
            with pytest.raises(FederationError) as err:
                sites.upload(out, delta, 1, "delta")
            assert (err.value.code, err.value.reason) == ("PERMISSION_DENIED", "not_selected")
            sites.register(LATE)  # while round 1 is open: in the pool from round 2 on
            assert sites.poll(LATE, 0) == pb.ROUND_ACTION_WAIT
        for s in sorted(drawn):
            assert sites.upload(s, delta, r, "delta").committed
        assert fed.wait_checkpointed(r, 30), f"round {r} did not commit with {drawn}"
        trained.append(drawn)
    assert LATE in trained[1]

    rows = [json.loads(x) for x in (fed.layout.rounds_jsonl).read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2, 3]
    assert [r["num_sites"] for r in rows] == [2, 2, 2]
    assert [set(r["drawn"]) for r in rows] == trained
    assert [set(r["sites"]) for r in rows] == trained
    assert [(r["pool_size"], r["quorum"]) for r in rows] == [(3, 2), (4, 2), (4, 2)]
    with fed.layout.rounds_csv.open() as f:
        table = list(csv.DictReader(f))
    assert [(r["pool_size"], r["quorum"]) for r in table] == [("3", "2"), ("4", "2"), ("4", "2")]
