"""A scope bigger than one message goes in parts each way, and the round's result does not
change (runtimes/push/parts.py, issue 30 item 2).

The runtime is the push driver's own contract run in process (as in test_push_faults.py):
every task goes to the unchanged site. With a message budget of one byte every window
holds one chunk, so the broadcast of the numpy test scope (two chunks) takes a PART task
before its work task and every upload is pulled a message at a time; the final
master and rounds.jsonl equal the local run's.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest

from dvla.common.config import load_config
from dvla.runtimes.push import parts
from dvla.runtimes.push import tasks as T
from dvla.runtimes.push.server import run_federation
from dvla.runtimes.push.site import TaskSite
from tests.runtimes.equivalence import CONFIG, figures, master

SITES = ["site-0", "site-1"]


def _run(tmp: Path) -> tuple[Path, Counter[bytes], int]:
    sites = {s: TaskSite(s, tmp / "sites" / s) for s in SITES}
    kinds: Counter[bytes] = Counter()
    largest = 0

    def send(tasks: dict[str, T.Task]) -> dict[str, T.Task | BaseException]:
        nonlocal largest
        out: dict[str, T.Task | BaseException] = {}
        for sid, task in tasks.items():
            kinds[T.one(task, "kind")] += 1
            reply = sites[sid].handle(task)
            for msg in (task, reply):
                largest = max(largest, len(T.many(msg, "download") + T.many(msg, "upload")))
            out[sid] = reply
        return out

    outcome = run_federation(load_config(CONFIG), tmp / "server", SITES, send, runtime="test")
    assert outcome.done
    for s in SITES:  # nothing spooled is left behind
        assert not list((tmp / "sites" / s / parts.DIR).glob("*"))
    return tmp, kinds, largest


def test_a_scope_in_one_byte_messages_ends_as_in_one_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, local_run: Callable[..., Path]
) -> None:
    monkeypatch.setenv(parts.ENV, "1")
    split, kinds, largest = _run(tmp_path)
    local = local_run({"name": "fedavg"})
    assert master(split) == master(local)  # the fp32 master, bit for bit
    assert figures(split) == figures(local)
    # One chunk a window (with the header or the trailer): the header and chunk 0 in a PART
    # task before each round's work task, which brings chunk 1 and the trailer; each upload
    # pulled a message at a time: the initial one (open, 4 fp32 chunks, trailer) and 6
    # deltas (open, 2 chunks, trailer). Joins and work tasks are as many as unsplit.
    assert kinds == Counter({T.JOIN: 2, T.WORK: 7, T.PART: 6, T.PULL: 5 + 6 * 3})
    assert largest == 2
