"""The ready file: JSON written atomically once a daemon has bound its ports.

Tests and the launcher wait for it instead of guessing ports or sleeping.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from dvla.common.atomic import write_json_atomic


def write_ready_file(path: Path, **fields: Any) -> None:
    write_json_atomic(path, dict(fields, pid=os.getpid()))


def wait_ready_file(path: Path, timeout_s: float, alive: Any = None) -> dict[str, Any]:
    """Poll for ``path`` until it parses; ``alive()`` False aborts early (process died)."""
    deadline = time.monotonic() + timeout_s
    delay = 0.01
    while True:
        try:
            got = json.loads(path.read_text())
            if isinstance(got, dict):
                return got
        except (OSError, ValueError):
            pass  # not there yet, or half-written by a process that is not ours
        if alive is not None and not alive():
            raise RuntimeError(f"process exited before writing its ready file {path}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"no ready file at {path} after {timeout_s:.0f} s")
        time.sleep(delay)  # polling a file: there is no event to wait on
        delay = min(delay * 2, 0.2)


def parse_hostport(value: str) -> tuple[str, int]:
    host, sep, port = value.rpartition(":")
    if not sep or not host:
        raise ValueError(f"address {value!r} is not HOST:PORT (e.g. 127.0.0.1:0)")
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"address {value!r}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"address {value!r}: port {p} is outside 0-65535")
    return host.strip("[]"), p
