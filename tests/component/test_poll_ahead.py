"""A site sends its next long poll as its upload's last message goes out (client/site.py
``_poll_ahead``): real site daemons over gRPC against the in-process server."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import grpc
import pytest
from prometheus_client import CollectorRegistry

from dvla.client.backends.numpy_backend import NumpyBackend
from dvla.client.metrics import ClientMetrics
from dvla.client.site import SiteDaemon
from dvla.client.transport import GrpcTransport
from dvla.common.config import parse_config
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS
from dvla.server.scope import expected_scope
from dvla.v1 import federation_pb2 as pb

from .conftest import base_config


class RecordingTransport(GrpcTransport):
    """gRPC, with the order of a site's calls written down: ("poll", after_round) when a
    long poll goes out, ("posted", round) when a download is posted ahead of its round,
    ("download", round) when one is asked for, ("uploaded", round) when an upload's
    answer is back."""

    def __init__(self, channel, log: list[tuple[str, int]], lock: threading.Lock) -> None:  # type: ignore[no-untyped-def]
        super().__init__(channel)
        self.log, self.lock = log, lock

    def wait_round(self, req, waker):  # type: ignore[no-untyped-def]
        with self.lock:
            self.log.append(("poll", req.after_round))
        return super().wait_round(req, waker)

    def download_ahead(self, req):  # type: ignore[no-untyped-def]
        with self.lock:
            self.log.append(("posted", req.round))
        return super().download_ahead(req)

    def download(self, req):  # type: ignore[no-untyped-def]
        with self.lock:
            self.log.append(("download", req.round))
        return super().download(req)

    def upload(self, messages, timeout_s=None):  # type: ignore[no-untyped-def]
        opened: list[int] = []

        def watch():  # type: ignore[no-untyped-def]
            for m in messages:
                if isinstance(m, pb.UploadRequest) and m.WhichOneof("item") == "open":
                    opened.append(m.open.round if m.open.kind == pb.PAYLOAD_KIND_DELTA else -1)
                yield m

        resp = super().upload(watch(), timeout_s)
        with self.lock:
            self.log.append(("uploaded", opened[0]))
        return resp


@pytest.fixture
def federation(make_server, tmp_path: Path):  # type: ignore[no-untyped-def]
    cfg = base_config()
    cfg["fl"]["rounds"] = 3
    exp = parse_config(cfg)
    server = make_server(cfg, scope=expected_scope(exp, bootstrap_site="site-0"))
    return server, exp


def test_the_next_long_poll_goes_out_before_the_upload_is_answered(
    federation, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    server, exp = federation
    logs: dict[str, list[tuple[str, int]]] = {}
    lock = threading.Lock()
    daemons, channels = [], []
    for site in ("site-0", "site-1"):
        channel = grpc.insecure_channel(server.address, options=CLIENT_CHANNEL_OPTIONS)
        channels.append(channel)
        logs[site] = []
        daemons.append(
            SiteDaemon(
                RecordingTransport(channel, logs[site], lock),
                exp,
                site,
                NumpyBackend(exp.backend, site_id=site),  # type: ignore[arg-type]
                tmp_path / site,
                ClientMetrics(CollectorRegistry()),
                retry_budget_s=30,
            )
        )
    errors: list[BaseException] = []

    def run(d: SiteDaemon) -> None:
        try:
            d.run()
        except BaseException as err:  # reported below
            errors.append(err)

    threads = [threading.Thread(target=run, args=(d,), daemon=True) for d in daemons]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    for d in daemons:
        d.stop()
    for c in channels:
        c.close()
    assert not errors, errors
    assert all(not t.is_alive() for t in threads), "a site did not finish the experiment"
    assert server.fed.completed == 3

    for site, calls in logs.items():
        for r in (1, 2, 3):
            # The poll for the round after r went out before r's upload was answered,
            # and only one did: the loop took its answer instead of polling again.
            assert calls.count(("poll", r)) == 1, (site, calls)
            assert calls.index(("poll", r)) < calls.index(("uploaded", r)), (site, calls)
        # Each round's download was posted before the upload of the round before, and
        # it was the one used: no download was asked for once the plan was in. Round 1
        # follows the initial upload; no download is posted past the last round.
        for r in (2, 3):
            assert calls.index(("posted", r)) < calls.index(("uploaded", r - 1)), (site, calls)
            assert ("download", r) not in calls, (site, calls)
        assert ("download", 1) in calls and ("posted", 4) not in calls, (site, calls)
    # The bootstrap site's initial upload is not polled ahead: until it commits, the
    # server would answer "upload the initial scope" again (and refuse the second one).
    initial = logs["site-0"].index(("uploaded", -1))
    assert logs["site-0"][: initial + 2] == [("poll", 0), ("uploaded", -1), ("poll", 0)]
    assert server.rejected("initial_not_expected") == 0
    # Every round folded both sites' deltas.
    rows = [json.loads(x) for x in server.fed.layout.rounds_jsonl.read_text().splitlines()]
    assert [(r["round"], r["num_sites"]) for r in rows] == [(1, 2), (2, 2), (3, 2)]
