"""The experiment's initial stream digest, computed on a thread beside the port binding.

A numpy experiment's scope is seeded, so the server derives its initial digest itself
(``server/scope.py``) by drawing and hashing every parameter: 27 s at 1.62 B parameters
(issue 30). Computed before the ports were bound, it kept the server without a ready
file or a health answer that long. It now runs on a thread of its own from the start:
the server binds, writes its ready file and answers health and metrics at once. The one
request that needs the digest, a registration checked against the experiment's scope,
waits for it (``REGISTER_WAIT_S`` at most) and is told to retry past that; a resumed
checkpoint's initial digest is compared once it is known. A failure stops the server
with the error (``on_failure``).
"""

from __future__ import annotations

import contextvars
import threading
import time
from collections.abc import Callable

import structlog

from dvla.server.sites import FederationError

log = structlog.get_logger("dvla.server")

# How long a registration waits for the digest before it is told to retry: under the
# 30 s deadline a site gives Register (client/transport.py), so that the site hears a
# reason, not a DEADLINE_EXCEEDED; it retries UNAVAILABLE with backoff.
REGISTER_WAIT_S = 20.0


class DigestFailed(RuntimeError):
    """The initial digest could not be computed, or disagrees with the checkpoint's."""


class PendingDigest:
    """One digest, computed once on its own thread; requests wait on it, bounded."""

    def __init__(self, compute: Callable[[], str], what: str) -> None:
        self._compute = compute
        self.what = what  # for messages: "the experiment's 1000000000 parameters"
        self._cond = threading.Condition()
        self._value: str | None = None
        self._error: DigestFailed | None = None
        self._expected: list[tuple[str, str]] = []  # (digest, message if it differs)
        self._on_failure: list[Callable[[DigestFailed], None]] = []
        self._waiters = 0
        self._started = time.monotonic()

    def start(self) -> PendingDigest:
        self._started = time.monotonic()
        log.info("scope.digest_started", what=self.what)
        # In the caller's log context (the experiment), which a new thread does not inherit.
        ctx = contextvars.copy_context()
        threading.Thread(
            target=ctx.run, args=(self._run,), name="dvla-initial-digest", daemon=True
        ).start()
        return self

    def _run(self) -> None:
        try:
            value = self._compute()
        except Exception as err:
            self._fail(
                DigestFailed(
                    f"cannot compute the initial digest of {self.what}: {type(err).__name__}: {err}"
                )
            )
            return
        with self._cond:
            self._value = value
            wrong = [why for want, why in self._expected if want != value]
            self._cond.notify_all()
        if wrong:
            self._fail(DigestFailed(wrong[0]))
            return
        log.info(
            "scope.digest_ready", what=self.what, seconds=round(time.monotonic() - self._started, 3)
        )

    def _fail(self, err: DigestFailed) -> None:
        with self._cond:
            self._error = err
            self._value = None  # a digest that disagrees serves nobody
            callbacks = list(self._on_failure)
            self._cond.notify_all()
        log.error("scope.digest_failed", what=self.what, error=str(err))
        for cb in callbacks:
            cb(err)

    def on_failure(self, cb: Callable[[DigestFailed], None]) -> None:
        """Call ``cb`` with the error once the digest fails (at once if it has)."""
        with self._cond:
            err = self._error
            if err is None:
                self._on_failure.append(cb)
        if err is not None:
            cb(err)

    def expect(self, digest: str, message: str) -> None:
        """The digest must be ``digest``; otherwise it fails with ``message`` (raised
        here as ValueError when the digest is known already)."""
        with self._cond:
            if self._value is None:
                self._expected.append((digest, message))
                return
            differs = self._value != digest
        if differs:
            raise ValueError(message)

    def wait(self, timeout_s: float | None = None) -> str:
        """The digest, waiting ``timeout_s`` (default ``REGISTER_WAIT_S``) for it; past
        that a retryable refusal that says why."""
        wait_s = REGISTER_WAIT_S if timeout_s is None else timeout_s
        with self._cond:
            self._waiters += 1
            self._cond.notify_all()
            try:
                self._cond.wait_for(lambda: self._value is not None or self._error, wait_s)
            finally:
                self._waiters -= 1
            if self._error is not None:
                raise FederationError(
                    "UNAVAILABLE",
                    "scope_digest_failed",
                    f"the server could not compute the initial digest of {self.what} and is "
                    "stopping; retry once it is restarted",
                )
            if self._value is None:
                raise FederationError(
                    "UNAVAILABLE",
                    "scope_digest_pending",
                    f"the server is still computing the initial digest of {self.what} "
                    f"({time.monotonic() - self._started:.0f} s so far), which every "
                    "registrant is checked against; retry",
                )
            return self._value

    @property
    def done(self) -> bool:
        with self._cond:
            return self._value is not None or self._error is not None

    def await_waiters(self, n: int, timeout_s: float) -> bool:
        """Until ``n`` requests wait on the digest (for tests and tools); True if so."""
        with self._cond:
            return self._cond.wait_for(lambda: self._waiters >= n, timeout_s)
