"""How a peer's string is repeated back: cut, so a 100 kB name or id costs a line.

Status messages travel in gRPC's trailing metadata, which refuses ~8 KB and more, and
log lines are read by people: both repeat at most ``MAX_ECHO`` characters of whatever a
peer sent, and say how long it really was.
"""

from __future__ import annotations

MAX_ECHO = 80


def echo(s: str, limit: int = MAX_ECHO) -> str:
    """For a message: repr, cut to ``limit`` characters."""
    return repr(s) if len(s) <= limit else repr(s[:limit]) + f"... ({len(s)} characters)"


def clip(s: str, limit: int = MAX_ECHO) -> str:
    """For a log field (JSON-escaped there): cut to ``limit`` characters."""
    return s if len(s) <= limit else f"{s[:limit]}... ({len(s)} characters)"
