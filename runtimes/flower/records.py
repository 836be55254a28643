"""The one Flower record a decent-vla task or reply rides in, on both ends of the adapter.

The server's ServerApp (``runtimes/flower/server_app.py``) and the site's ClientApp
(``runtimes/flower/client_app.py``) put a task's entries (``runtimes/push/tasks.py``) into one
``ConfigRecord`` named :data:`RECORD` as they are, bytes or lists of bytes: the bf16
chunks reach the other end as they are on our wire, never through Flower's float arrays.
"""

from __future__ import annotations

from flwr.app import ConfigRecord, RecordDict

from dvla.runtimes.push import tasks as T

RECORD = "dvla"  # the ConfigRecord a task or a reply rides in


def to_record(task: T.Task) -> RecordDict:
    """The content of a Flower message that carries ``task``."""
    return RecordDict({RECORD: ConfigRecord(dict(task))})


def from_record(content: RecordDict) -> T.Task | None:
    """The task a Flower message's content carries; None when it has no decent-vla record
    (each end words that error for its own reader)."""
    rec = content.config_records.get(RECORD)
    if rec is None:
        return None
    return {k: v for k, v in rec.items() if isinstance(v, bytes | list)}
