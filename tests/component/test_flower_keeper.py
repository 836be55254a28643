"""The site's keeper under Flower's deployment (runtimes/flower/keeper.py) and the kept
initial digest (runtimes/push/initial_digest.py), without Flower: tasks forwarded over
the keeper's socket as the short-lived ClientApps forward them, a keeper that goes
mid-task, one that goes with its SuperNode, and sites built again over their scope."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dvla.common.config import load_config
from dvla.runtimes.flower import keeper as K
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.server import run_federation
from dvla.runtimes.push.site import TaskSite
from dvla.v1 import federation_pb2 as pb
from tests.component.test_push import CONFIG, _masters, sites_send
from tests.procs import child_env

RUN, NODE = 7, 1234567890123


THREADS: dict[K.Keeper, threading.Thread] = {}  # each keeper's serving thread


@pytest.fixture
def keepers(tmp_path: Path) -> Iterator[dict[str, K.Keeper]]:
    """A keeper per site, serving on a thread of this process (as its own process would)."""
    made: dict[str, K.Keeper] = {}
    threads: list[threading.Thread] = []
    # Under pytest's tmp path the socket path runs past sockaddr_un's 108 bytes: the
    # keeper reaches it through its folder's descriptor.
    root = tmp_path / ("deep-" * 12) / "sites"
    for sid in ("site-0", "site-1"):
        (root / sid).mkdir(parents=True)
        made[sid] = K.Keeper(root / sid, sid, RUN, NODE, None)
        up = threading.Event()
        t = threading.Thread(target=made[sid].serve, args=(60.0, up.set), daemon=True)
        t.start()
        assert up.wait(10)
        threads.append(t)
        THREADS[made[sid]] = t
    yield made
    for k in made.values():
        sock = K._connect(k.path)
        if sock is not None:
            with sock:
                K._send(sock, b"S", b"")
    for t in threads:
        t.join(10)
    THREADS.clear()


def _settings(k: K.Keeper) -> dict[str, Any]:
    return {"site-id": k.site.site_id, "state-dir": str(k.state_dir)}


def test_tasks_forwarded_to_a_keeper_build_the_backend_once_and_end_on_the_same_master(
    tmp_path: Path, keepers: dict[str, K.Keeper], digests: list[int], monkeypatch: Any
) -> None:
    """A join and three rounds per site, each task forwarded by a fresh connection as a
    ClientApp per message forwards it: one backend and one digest pass per site, and
    the rounds' masters byte for byte those of sites answering in process."""
    from dvla.client import backends

    built: list[str] = []
    build = backends.build_backend

    def counted(exp: Any, **kw: Any) -> Any:
        built.append(kw["site_id"])
        return build(exp, **kw)

    monkeypatch.setattr(backends, "build_backend", counted)
    exp = load_config(CONFIG)
    assert len(str(keepers["site-0"].path)) > K._SUN_PATH_MAX

    def send(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        return {s: K.forward(t, _settings(keepers[s]), RUN, NODE) for s, t in tasks.items()}

    ids = sorted(keepers)
    assert run_federation(exp, tmp_path / "kept-server", ids, send, runtime="test").done
    assert sorted(built) == ids and len(digests) == len(ids)
    assert all(k.served >= 1 + exp.fl.rounds for k in keepers.values())
    _, local = sites_send(tmp_path / "local")
    assert run_federation(exp, tmp_path / "local-server", ids, local, runtime="test").done
    assert _masters(tmp_path / "kept-server") == _masters(tmp_path / "local-server")


def test_a_task_for_another_run_is_refused_and_the_keeper_goes(
    keepers: dict[str, K.Keeper],
) -> None:
    threads = THREADS
    """A keeper answers only its own run, node and site; a task that failed ends it."""
    k = keepers["site-0"]
    sock = K._connect(k.path)
    assert sock is not None
    with sock:
        head = {"run": RUN + 1, "node": NODE, "site": "site-0"}
        K._send(sock, b"H", json.dumps(head).encode())
        frame = K._recv(sock)
    assert frame is not None and frame[0] == b"E"
    assert b"this keeper serves" in frame[1]
    threads[k].join(10)
    assert not threads[k].is_alive() and not k.path.exists()  # the next task starts anew


def test_a_keeper_gone_mid_task_fails_the_task_at_once(tmp_path: Path) -> None:
    """What the ClientApp sees of a keeper that crashed: the stream's end, raised as the
    site's failure, not a wait."""
    state = tmp_path / "site-0"
    state.mkdir()
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(K.socket_path(state, RUN, NODE)))
    srv.listen(1)

    def crash() -> None:
        conn, _ = srv.accept()
        K._recv(conn)  # the header, then gone before any answer
        conn.close()

    t = threading.Thread(target=crash, daemon=True)
    t.start()
    with pytest.raises(K.KeeperError, match=r"exited before it answered|went mid-task"):
        K.forward({"kind": T.JOIN}, {"site-id": "site-0", "state-dir": str(state)}, RUN, NODE)
    t.join(10)
    srv.close()


def test_a_keeper_process_exits_with_its_supernode(tmp_path: Path) -> None:
    """Started as a ClientApp starts it, watching a stand-in SuperNode: it listens, and
    once the stand-in exits it is gone too, socket and all."""
    node = subprocess.Popen(
        [sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE
    )
    state = tmp_path / "site-0"
    argv = [sys.executable, "-m", "dvla.runtimes.flower.keeper", "--state-dir", str(state)]
    argv += ["--site-id", "site-0", "--run-id", str(RUN), "--node-id", str(NODE)]
    argv += ["--watch", str(node.pid)]
    state.mkdir()
    keeper = subprocess.Popen(argv, stdout=subprocess.PIPE, env=child_env())
    try:
        assert keeper.stdout is not None and keeper.stdout.readline() == b"ready\n"
        assert K._connect(K.socket_path(state, RUN, NODE)) is not None
        assert node.stdin is not None
        node.stdin.close()
        node.wait(10)
        assert keeper.wait(30) == 0
    finally:
        node.kill()
        keeper.kill()


def _join(exp: Any) -> T.Task:
    resp = pb.GetExperimentResponse(experiment=exp.name, config_json=exp.canonical_json())
    return {"kind": T.JOIN, "experiment": resp.SerializeToString()}


def _registered(reply: T.Task) -> bytes:
    return bytes(pb.RegisterRequest.FromString(T.one(reply, "register")).initial_sha256)


def test_a_site_built_again_over_its_unchanged_scope_takes_no_digest_pass(
    tmp_path: Path, digests: list[int]
) -> None:
    """A second TaskSite over the same state directory (a new process, a keeper started
    again) registers the digest the first took, without a pass; another experiment's
    scope (another seed) is hashed again."""
    exp = load_config(CONFIG)
    first = _registered(TaskSite("site-0", tmp_path / "site-0").handle(_join(exp)))
    again = _registered(TaskSite("site-0", tmp_path / "site-0").handle(_join(exp)))
    assert again == first and len(digests) == 1
    other = exp.model_copy(update={"backend": exp.backend.model_copy(update={"seed": 1})})
    moved = _registered(TaskSite("site-0", tmp_path / "site-0").handle(_join(other)))
    assert moved != first and len(digests) == 2
