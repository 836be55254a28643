"""Guards on the bulk streams: nobody can starve the handlers (issue 13).

Every Upload and Download holds one of gRPC's worker threads for as long as it runs, so
a peer that opens streams and then says nothing, or dribbles a byte at a time, would hold
the pool. A stream is unidentified until its first message names a site whose session
it holds: unidentified streams are bounded overall and per connection (an honest site
opens at most two at once), identified ones per site (one upload and one download), so a
peer without a session cannot take a site's place, and no site can take another's. A
watchdog thread cancels a stream that has made no progress for too long:
``first_message_s`` until its first message, ``stall_s`` between messages after that.
Cancelling from another thread is what gRPC offers for this: the call ends for both
ends, the handler's blocked read or write returns, and the thread is free.

A site's newer download replaces its older one (a site that lost its link reconnects and
resumes before the server notices the old stream is gone); a second concurrent upload of
one site is refused, since the session it feeds is single-writer.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import structlog

from dvla.server.sites import FederationError

log = structlog.get_logger("dvla.server")
# An honest site opens at most one upload and one download at once, but the channels of
# one process share a connection (gRPC's subchannel pool: 32 sites of one test process,
# or sites behind one HTTP/2 proxy); past this many streams that have not named their
# site, one connection is refused more (RESOURCE_EXHAUSTED, which sites retry).
MAX_UNIDENTIFIED_PER_CONNECTION = 64


class Cancellable(Protocol):
    def cancel(self) -> None: ...


@dataclass(eq=False)
class Ticket:
    """One open stream, as the guard sees it."""

    guard: StreamGuard
    context: Cancellable
    peer: str  # the connection (gRPC's peer string: address and port)
    opened_at: float
    last_progress: float
    kind: str = ""  # "upload" | "download" once bound to a site
    site_id: str = ""
    messages: int = 0
    cancelled: bool = field(default=False)

    def progress(self) -> None:
        self.messages += 1
        self.last_progress = self.guard.clock()  # one float: no lock

    def bind(self, kind: str, site_id: str) -> None:
        self.guard.bind(self, kind, site_id)

    def close(self) -> None:
        self.guard.close(self)


class StreamGuard:
    def __init__(
        self,
        max_unidentified: int,
        first_message_s: float,
        stall_s: float,
        on_refuse: Callable[[str], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_unidentified = max_unidentified
        self.first_message_s = first_message_s
        self.stall_s = stall_s
        self.on_refuse = on_refuse  # counts what the watchdog cuts, under its reason
        self.clock = clock
        self._lock = threading.Lock()
        self._open: set[Ticket] = set()
        self._unidentified: dict[str, int] = {}  # per connection
        self._bound: dict[tuple[str, str], Ticket] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ streams
    def open(self, context: Cancellable, peer: str) -> Ticket:
        now = self.clock()
        with self._lock:
            # The caller counts a refusal.
            if sum(self._unidentified.values()) >= self.max_unidentified:
                raise FederationError(
                    "RESOURCE_EXHAUSTED",
                    "too_many_streams",
                    f"the server has {self.max_unidentified} streams open that have not "
                    "named their site yet, its limit; retry shortly",
                )
            if self._unidentified.get(peer, 0) >= MAX_UNIDENTIFIED_PER_CONNECTION:
                raise FederationError(
                    "RESOURCE_EXHAUSTED",
                    "too_many_streams",
                    f"this connection has {MAX_UNIDENTIFIED_PER_CONNECTION} streams open "
                    "that have not named their site yet; retry once one has",
                )
            t = Ticket(self, context, peer, now, now)
            self._open.add(t)
            self._unidentified[peer] = self._unidentified.get(peer, 0) + 1
            return t

    def _identified(self, t: Ticket) -> None:
        n = self._unidentified.get(t.peer, 0) - 1
        if n > 0:
            self._unidentified[t.peer] = n
        else:
            self._unidentified.pop(t.peer, None)

    def bind(self, t: Ticket, kind: str, site_id: str) -> None:
        key = (kind, site_id)
        with self._lock:
            if t.cancelled:
                # Cut off or replaced (a download posted ahead that binds again after its
                # wait): it must not take its place back from the stream that replaced it.
                return
            old = self._bound.get(key)
            if old is not None and old is not t:
                if kind == "upload":
                    raise FederationError(
                        "ABORTED",
                        "concurrent_stream",
                        f"site {site_id!r} has another upload stream open; one at a time "
                        "(retry once it ends)",
                    )
                old.cancelled = True
                old.context.cancel()  # a resumed download replaces the stale one
                self.on_refuse("replaced_stream")
            if not t.kind:
                self._identified(t)
            t.kind, t.site_id = kind, site_id
            self._bound[key] = t

    def close(self, t: Ticket) -> None:
        with self._lock:
            if t not in self._open:
                return
            self._open.discard(t)
            if not t.kind:
                self._identified(t)
            elif self._bound.get((t.kind, t.site_id)) is t:
                del self._bound[(t.kind, t.site_id)]

    def cut(self, site_id: str, reason: str) -> int:
        """Cancel every stream bound to ``site_id`` (put out of the federation: a revoked
        certificate), counted under ``reason``; how many there were."""
        with self._lock:
            cut = [t for t in self._open if t.site_id == site_id and not t.cancelled]
            for t in cut:
                t.cancelled = True
        for t in cut:
            t.context.cancel()
            self.on_refuse(reason)
            log.warning(
                "stream.cancelled", reason=reason, kind=t.kind, site=site_id, messages=t.messages
            )
        return len(cut)

    @property
    def open_streams(self) -> int:
        with self._lock:
            return len(self._open)

    # ------------------------------------------------------------------ watchdog
    def sweep(self) -> list[Ticket]:
        """Cancel every stream past its progress deadline; return them."""
        now = self.clock()
        with self._lock:
            late = [
                t
                for t in self._open
                if not t.cancelled
                and now - t.last_progress
                > (self.first_message_s if t.messages == 0 else self.stall_s)
            ]
            for t in late:
                t.cancelled = True
        for t in late:
            t.context.cancel()
            reason = "stream_first_message_timeout" if t.messages == 0 else "stream_stalled"
            self.on_refuse(reason)
            log.warning(
                "stream.cancelled",
                reason=reason,
                kind=t.kind or "unbound",
                site=t.site_id or None,
                messages=t.messages,
                idle_s=round(now - t.last_progress, 1),
            )
        return late

    def start(self) -> None:
        interval = max(0.05, min(self.first_message_s, self.stall_s) / 4)

        def run() -> None:
            while not self._stop.wait(interval):  # a periodic timer, not a synchronisation
                self.sweep()

        self._thread = threading.Thread(target=run, name="dvla-stream-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
