"""dvla-server binds, writes its ready file and answers health before a seeded scope's
initial digest is computed (issue 30 item 4); a registration waits for the digest, and a
digest that fails stops the server with the error.

The server runs in-process (``serve``) with its signal handlers captured, and the digest
is held on an event: no big scope, no sleeps.
"""

from __future__ import annotations

import signal
import threading
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest
import yaml
from grpc_health.v1 import health_pb2, health_pb2_grpc

from dvla.common import exitcodes
from dvla.common.chunkwire import federation_stub
from dvla.common.config import load_config, parse_config
from dvla.common.numpy_scope import initial_digest, scope_manifest
from dvla.common.readyfile import wait_ready_file
from dvla.server import main as server_main
from dvla.server import scope as scope_mod
from dvla.server.pending_digest import DigestFailed
from dvla.server.scope import ExpectedScope
from dvla.v1 import federation_pb2 as pb
from tests.component.conftest import manifest_pb

CFG = {
    "name": "startup",
    "backend": {"name": "numpy", "shapes": [[64, 32], [32]]},
    "data": {"partitioning": {"num_clients": 2}},
    "fl": {"rounds": 1, "local_steps": 1},
    "transfer": {"chunk_size_bytes": 4096},
    "server": {"done_grace_s": 0},
}


class Started:
    """A dvla-server in a thread: its scope, its SIGTERM handler, its exit."""

    def __init__(self) -> None:
        self.scope: ExpectedScope | None = None
        self.handlers: dict[int, Any] = {}
        self.code: int | None = None
        self.error: BaseException | None = None
        self.thread: threading.Thread | None = None

    def term(self) -> None:
        self.handlers[signal.SIGTERM](signal.SIGTERM, None)


@pytest.fixture
def start(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., Started]]:
    started: list[Started] = []

    def run(digest: Callable[..., str]) -> Started:
        s = Started()
        monkeypatch.setattr(scope_mod, "initial_digest", digest)
        real_scope = server_main.expected_scope

        def keep_scope(*a: Any, **kw: Any) -> ExpectedScope:
            s.scope = real_scope(*a, **kw)
            return s.scope

        monkeypatch.setattr(server_main, "expected_scope", keep_scope)
        # signal.signal works in the main thread only; the test calls the handler.
        monkeypatch.setattr(server_main.signal, "signal", lambda n, h: s.handlers.__setitem__(n, h))
        (tmp_path / "exp.yaml").write_text(yaml.safe_dump(CFG))
        args = server_main.build_parser().parse_args(
            [
                "--config",
                str(tmp_path / "exp.yaml"),
                "--state-dir",
                str(tmp_path / "state"),
                "--ready-file",
                str(tmp_path / "ready.json"),
                "--listen",
                "127.0.0.1:0",
                "--insecure",
            ]
        )
        exp = load_config(args.config)

        def body() -> None:
            try:
                s.code = server_main.serve(exp, args)
            except BaseException as err:
                s.error = err

        s.thread = threading.Thread(target=body, daemon=True)
        s.thread.start()
        started.append(s)
        return s

    yield run
    for s in started:
        if s.thread is not None and s.thread.is_alive() and signal.SIGTERM in s.handlers:
            s.term()
        if s.thread is not None:
            s.thread.join(timeout=30)


def _register_request() -> pb.RegisterRequest:
    cfg = parse_config(CFG).backend
    return pb.RegisterRequest(
        site_id="site-a",
        software_version="test",
        manifest=manifest_pb(scope_manifest(cfg)),  # type: ignore[arg-type]
        initial_sha256=bytes.fromhex(initial_digest(cfg, 4096)),  # type: ignore[arg-type]
        backend="wire",
        num_train_samples=10,
    )


def test_the_server_answers_before_the_digest_and_a_registration_waits_for_it(
    tmp_path: Path, start: Callable[..., Started]
) -> None:
    gate = threading.Event()

    def slow_digest(*a: Any) -> str:
        assert gate.wait(timeout=60), "the test never released the digest"
        return initial_digest(*a)

    s = start(slow_digest)
    ready = wait_ready_file(tmp_path / "ready.json", 30, alive=s.thread.is_alive)  # type: ignore[union-attr]
    assert s.scope is not None and s.scope.pending is not None and not s.scope.pending.done
    with grpc.insecure_channel(ready["grpc_address"]) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        got = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert got.status == health_pb2.HealthCheckResponse.SERVING
        with urllib.request.urlopen(f"http://{ready['metrics_address']}/readyz", timeout=10) as r:
            assert r.status == 200
        stub = federation_stub(ch)
        call = stub.Register.future(_register_request(), timeout=60)
        assert s.scope.pending.await_waiters(1, timeout_s=30)  # it waits on the digest
        assert not call.done()
        # Health answers while a registration waits.
        got = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert got.status == health_pb2.HealthCheckResponse.SERVING
        gate.set()
        resp = call.result(timeout=30)
        assert resp.session_token and resp.upload_initial
    s.term()
    s.thread.join(timeout=30)  # type: ignore[union-attr]
    assert s.error is None and s.code == exitcodes.INTERRUPTED


def test_a_failed_digest_stops_the_server_with_the_error(start: Callable[..., Started]) -> None:
    def broken(*a: Any) -> str:
        raise MemoryError("no room for the scope's blocks")

    s = start(broken)
    s.thread.join(timeout=30)  # type: ignore[union-attr]
    assert not s.thread.is_alive()  # type: ignore[union-attr]
    assert isinstance(s.error, DigestFailed)
    assert "cannot compute the initial digest" in str(s.error)
    assert "no room for the scope's blocks" in str(s.error)
