"""A full disk under Flower and NVFlare ends the run with exit 6 and one line, never 3 or 1.

The ServerApp (``serve``) and the NVFlare controller (``control_flow``) run the federation
in a process of the runtime's, so each records its verdict in the state directory for
its launch (runtimes/verdict.py): here each is driven in process over TaskSites, with an
ENOSPC injected into a round's delta spool (as tests/component/test_push.py does); under
Flower the verdict's own rename fails too (it is written into the space the launch
reserved). The launches' verdict -> exit code mapping is checked on its own.
"""

from __future__ import annotations

import errno
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any
from uuid import uuid4

import pytest

from dvla.common import exitcodes
from dvla.runtimes import verdict
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.site import TaskSite
from tests.component.test_push import sites_send
from tests.runtimes.equivalence import CONFIG


@pytest.fixture
def full_after_round_0(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The server's state dir, whose disk is full once checkpoint 0 is written: the
    first round's delta spool meets ENOSPC."""
    from dvla.server import uploads

    server = tmp_path / "server"
    write = uploads.pwrite_all

    def pwrite_all(fd: int, data: memoryview, offset: int) -> None:
        if (server / "checkpoints" / "round-000000").exists():
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        write(fd, data, offset)

    monkeypatch.setattr(uploads, "pwrite_all", pwrite_all)
    return server


def _no_rename(monkeypatch: pytest.MonkeyPatch) -> None:
    """The verdict's atomic write meets the full disk too (it needs a new file)."""

    def full(path: Path, obj: Any, **_: Any) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(verdict, "write_json_atomic", full)


def _assert_disk_full(record: dict[str, Any] | None, server: Path) -> None:
    assert record is not None and record["done"] is False
    assert record["disk_full"].startswith(f"the disk of the state directory {server} is full")
    # What is on disk is as it was: checkpoint 0, no round 1.
    assert (server / "checkpoints" / "round-000000" / "master.safetensors").is_file()
    assert not (server / "checkpoints" / "round-000001").exists()


class _TaskGrid:
    """A Flower Grid whose nodes are TaskSites in this process (no SuperLink)."""

    def __init__(self, root: Path) -> None:
        self.sites = {1 + k: TaskSite(f"site-{k}", root / f"site-{k}") for k in range(2)}
        self.replies: dict[str, Any] = {}

    def get_node_ids(self) -> Iterable[int]:
        return list(self.sites)

    def push_messages(self, messages: Iterable[Any]) -> list[str]:
        """Each message answered at once; its reply waits for the pull."""
        from flwr.app import Message

        from dvla.runtimes.flower.records import from_record, to_record
        from dvla.runtimes.flower.server_app import HELLO

        ids = []
        for msg in messages:
            ident = str(uuid4())
            msg.metadata.__dict__["_message_id"] = ident  # what a Grid's push does
            site = self.sites[msg.metadata.dst_node_id]
            task = from_record(msg.content)
            assert task is not None
            reply = (
                {"site-id": site.site_id.encode()} if task["kind"] == HELLO else site.handle(task)
            )
            self.replies[ident] = Message(to_record(T.unpack(T.pack(reply))), reply_to=msg)
            ids.append(ident)
        return ids

    def pull_messages(self, message_ids: Iterable[str]) -> list[Any]:
        return [self.replies.pop(i) for i in list(message_ids) if i in self.replies]


def test_flower_serve_stops_on_a_full_disk_with_exit_6(
    tmp_path: Path, full_after_round_0: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The verdict's rename fails too: it is written into the launch's reserve."""
    from flwr.app import Context, RecordDict
    from flwr.supercore.task_identity import TaskIdentity

    from dvla.runtimes.flower import launch
    from dvla.runtimes.flower.server_app import OUTCOME_FILE, serve

    for key in ("_task_id", "_run_id", "_node_id"):  # what Flower's ServerApp process sets
        monkeypatch.setattr(TaskIdentity, key, 1)
    server = full_after_round_0
    verdict.reserve(server / OUTCOME_FILE)  # what the launch does before Flower starts
    _no_rename(monkeypatch)
    settings = {"experiment": str(CONFIG), "state-dir": str(server)}
    rc = serve(_TaskGrid(tmp_path / "sites"), Context(0, 0, {}, RecordDict(), {}), settings)  # type: ignore[arg-type]
    assert rc == exitcodes.CHECKPOINT_FAILED
    record = verdict.read(server / OUTCOME_FILE)
    _assert_disk_full(record, server)
    code, line = launch.failure(record)
    assert code == exitcodes.CHECKPOINT_FAILED
    assert line == f"the federation stopped: {record['disk_full']}"  # type: ignore[index]


def test_nvflare_control_flow_records_a_full_disk_for_exit_6(
    tmp_path: Path, full_after_round_0: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The verdict's rename still works (a spool's ENOSPC removed its half-written file)."""
    from dvla.runtimes.nvflare import launch
    from dvla.runtimes.nvflare.controller import OUTCOME_FILE, DvlaController, read_outcome

    server = full_after_round_0
    run_dir = server.parent
    ids, send = sites_send(tmp_path / "sites")
    ctl = DvlaController(str(CONFIG), str(server), ids)
    panics: list[str] = []
    monkeypatch.setattr(ctl, "_exchange", lambda tasks, *_: send(tasks))
    monkeypatch.setattr(ctl, "system_panic", lambda reason, _ctx: panics.append(reason))
    verdict.reserve(server / OUTCOME_FILE)  # what run_nvflare does before NVFlare starts
    ctl.control_flow(None, None)  # type: ignore[arg-type]
    _assert_disk_full(read_outcome(server), server)
    assert len(panics) == 1 and "No space left on device" in panics[0]
    assert launch.verdict(run_dir) == exitcodes.CHECKPOINT_FAILED


def test_the_launches_map_each_verdict_to_its_exit_code(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dvla.runtimes.flower import launch as flower
    from dvla.runtimes.nvflare import launch as nvflare
    from dvla.runtimes.nvflare.controller import OUTCOME_FILE

    path = tmp_path / "server" / OUTCOME_FILE
    full = "the disk of the state directory S is full (No space left on device); ..."
    cases = [
        # (the record, or None: only the launch's placeholder), Flower's code, NVFlare's
        ({"done": False, "disk_full": full}, 6, 6),
        ({"done": False, "reason": "x", "failed": "too few sites left: site-1"}, 5, 5),
        ({"done": False, "reason": "stopped"}, 3, 3),
        ({"done": True, "reason": "completed"}, 3, 0),  # Flower: short of the last checkpoint
        (None, 3, 1),  # the federation recorded nothing: it never ran to an end
    ]
    for record, flower_code, nvflare_code in cases:
        verdict.reserve(path)
        if record is not None:
            assert verdict.record(path, record)
        assert flower.failure(verdict.read(path))[0] == flower_code, record
        assert nvflare.verdict(tmp_path) == nvflare_code, record
    capsys.readouterr()
    verdict.reserve(path)
    verdict.record(path, {"done": False, "disk_full": full})
    nvflare.verdict(tmp_path)
    assert _own_lines(capsys) == [f"nvflare: the federation stopped: {full}"]


def _own_lines(capsys: pytest.CaptureFixture[str]) -> list[str]:
    """What a launch printed in its own words: its ``flower:`` / ``nvflare:`` lines (log
    events at warning and above reach stderr too, as whatever configuration an earlier
    test left renders them; they are the log file's, not the operator's one line)."""
    err = capsys.readouterr().err.splitlines()
    return [line for line in err if line.startswith(("flower: ", "nvflare: "))]


def test_flower_launch_exits_6_with_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The ServerApp met a full disk and wrote its verdict into the reserved space; only
    its final metrics file did (the last checkpoint is there): exit 6 all the same."""
    from dvla.common.config import load_config
    from dvla.common.state_layout import StateLayout
    from dvla.runtimes.flower import launch
    from dvla.runtimes.flower.server_app import OUTCOME_FILE

    shutil.copy(CONFIG, tmp_path / "config.yaml")
    StateLayout(tmp_path / "server").checkpoint(load_config(CONFIG).fl.rounds).mkdir(parents=True)
    full = f"the disk of the state directory {tmp_path / 'server'} is full (No space left)"

    def simulate(out: Path, sites: list[str], bootstrap: str | None) -> int:
        _no_rename(monkeypatch)
        assert verdict.record(out / "server" / OUTCOME_FILE, {"done": False, "disk_full": full})
        return launch._outcome(out)

    monkeypatch.setattr(launch, "configure_logging", lambda *a, **k: None)  # process-wide
    monkeypatch.setattr(launch, "simulate", simulate)
    rc = launch.main(["simulation", "--out", str(tmp_path), "--site", "site-0"])
    assert rc == exitcodes.CHECKPOINT_FAILED
    assert _own_lines(capsys) == [f"flower: the federation stopped: {full}"]

    # A full disk the launch itself meets (its own files) is exit 6 too.
    def full_disk(*_: object) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "flower"))

    monkeypatch.setattr(launch, "simulate", full_disk)
    assert launch.main(["simulation", "--out", str(tmp_path), "--site", "site-0"]) == 6
    (line,) = _own_lines(capsys)
    assert line.startswith(f"flower: the disk of the state directory {tmp_path / 'server'} is")


def test_a_verdict_goes_into_its_reserved_space_when_the_disk_is_full(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "outcome.json"
    verdict.reserve(path)
    assert verdict.read(path) is None  # the placeholder is no verdict
    _no_rename(monkeypatch)
    long = "x" * 5000  # shortened to fit the reserve, not dropped
    assert verdict.record(path, {"done": False, "failed": long})
    assert path.stat().st_size == verdict.RESERVED_BYTES
    got = verdict.read(path)
    assert got is not None and got["done"] is False and got["failed"].startswith("xxx")
    assert len(got["failed"]) < len(long) and got["failed"].endswith("...")
    # No reserve (an earlier run's launch did not make one): not written, and said so.
    path.unlink()
    assert verdict.record(path, {"done": False}) is False
    assert not path.exists()
