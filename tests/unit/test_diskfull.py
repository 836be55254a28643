"""A full disk ends in exit 6, and a failing cleanup (the final metrics file, written in
a ``finally``) never replaces the exit code of the error a daemon stops on.

The real full disk (a tmpfs) is tests/faults/test_disk_full.py; here the logic alone,
and dvla-server's main on a state directory whose checkpoint cannot be read."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import prometheus_client
import pytest
import yaml

from dvla.common import exitcodes
from dvla.common.atomic import write_bytes_atomic
from dvla.common.diskfull import disk_full, exit_after_cleanup
from dvla.server.checkpoint import CheckpointError

ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_full_disk_is_found_behind_the_errors_that_wrap_it() -> None:
    try:
        try:
            raise OSError(errno.EDQUOT, "Disk quota exceeded")
        except OSError as err:
            raise CheckpointError("could not write checkpoint of round 3") from err
    except CheckpointError as wrapped:
        found = disk_full(wrapped)
    assert found is not None and found.errno == errno.EDQUOT
    assert disk_full(OSError(errno.EIO, "Input/output error")) is None
    assert disk_full(RuntimeError("no OSError at all")) is None
    assert disk_full(None) is None


@pytest.mark.parametrize(
    ("code", "cleanup", "want"),
    [
        # What the run ended with stands when the cleanup went well.
        (exitcodes.OK, None, exitcodes.OK),
        (exitcodes.INTERRUPTED, None, exitcodes.INTERRUPTED),
        # A cleanup error never replaces an error's code ...
        (exitcodes.CHECKPOINT_FAILED, ENOSPC, exitcodes.CHECKPOINT_FAILED),
        (exitcodes.USAGE, ENOSPC, exitcodes.USAGE),
        (exitcodes.REFUSED, ENOSPC, exitcodes.REFUSED),
        (exitcodes.UNREACHABLE, ENOSPC, exitcodes.UNREACHABLE),
        # ... nor a clean end's, unless it is a full disk: then systemd must not restart.
        (exitcodes.OK, IsADirectoryError(errno.EISDIR, "Is a directory"), exitcodes.OK),
        (exitcodes.OK, ENOSPC, exitcodes.CHECKPOINT_FAILED),
        (exitcodes.INTERRUPTED, ENOSPC, exitcodes.CHECKPOINT_FAILED),
    ],
)
def test_exit_after_cleanup(code: int, cleanup: OSError | None, want: int) -> None:
    assert exit_after_cleanup(code, cleanup) == want


def test_a_failed_atomic_write_leaves_the_old_file_and_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "record.json"
    path.write_bytes(b"old")

    def full(fd: int) -> None:  # as a file system with delayed allocation reports it
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as info:
        write_bytes_atomic(path, b"new")
    assert info.value.errno == errno.ENOSPC
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record.json"]


def _server_main(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> int:
    """dvla-server's main on an experiment whose state directory holds a checkpoint that
    cannot be read (CheckpointError while the federation loads it: exit 6)."""
    from dvla.server import main as server_main

    monkeypatch.setattr(server_main, "configure_logging", lambda *a, **k: None)
    cfg = tmp_path / "exp.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "name": "diskfull",
                "backend": {"name": "numpy", "shapes": [[8]]},
                "data": {"partitioning": {"num_clients": 1}},
                "fl": {"rounds": 1},
            }
        )
    )
    state = tmp_path / "state"
    (state / "checkpoints" / "round-000001").mkdir(parents=True)
    (state / "checkpoints" / "round-000001" / "meta.json").write_text("{torn")
    return server_main.main(["--config", str(cfg), "--state-dir", str(state), "--insecure"])


def test_an_unwritable_metrics_file_keeps_the_checkpoint_exit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / "metrics.prom").mkdir()  # the final write fails: EISDIR
    assert _server_main(tmp_path, monkeypatch) == exitcodes.CHECKPOINT_FAILED
    err = capsys.readouterr().err
    assert "round-000001 is unreadable" in err


def test_a_full_disk_at_the_metrics_file_keeps_the_checkpoint_exit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full(path: str, registry: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)

    monkeypatch.setattr(prometheus_client, "write_to_textfile", full)
    assert _server_main(tmp_path, monkeypatch) == exitcodes.CHECKPOINT_FAILED
    assert not (tmp_path / "state" / "metrics.prom").exists()


def test_a_site_on_a_full_disk_exits_6_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from dvla.client import main as client_main

    def full(path: Path, **fields: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(client_main, "configure_logging", lambda *a, **k: None)
    monkeypatch.setattr(client_main, "write_ready_file", full)  # the site's first write
    state = tmp_path / "site-0"
    argv = ["--server", "127.0.0.1:1", "--site-id", "site-0", "--state-dir", str(state)]
    rc = client_main.main([*argv, "--ready-file", str(state / "ready.json"), "--insecure"])
    assert rc == exitcodes.CHECKPOINT_FAILED
    [line] = capsys.readouterr().err.splitlines()
    assert line.startswith(f"dvla-client: the disk of the state directory {state} is full")
    assert "No space left on device writing" in line and "free space and restart" in line
