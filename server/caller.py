"""Who makes a request, as its carrier saw it: all the server's rules read of a call.

The rules (``server/api.py``) run under every carrier. Over gRPC the servicer builds a
Caller from each call's ``ServicerContext``; under a push runtime (Flower, NVFlare) the
driver makes a site's calls in process with a Caller of its own. A Caller holds the
connection (the stream guard bounds unidentified streams per connection), the site id the
carrier authenticated (a client certificate's CN), and the call's control: whether it is
still on, ending it (the guard's watchdog, a download replaced by a fresh one), and what
to run once it ends however it ends.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from dvla.server.sites import FederationError, check_site_id


class CallControl(Protocol):
    """One call's life. ``grpc.ServicerContext`` has these three methods."""

    def is_active(self) -> bool:
        """False once the call ended: the peer cancelled it, or it was cut off."""
        ...

    def cancel(self) -> None:
        """End the call for both ends; a read or write blocked on it returns."""
        ...

    def add_callback(self, callback: Callable[[], None]) -> object:
        """Run ``callback`` once the call ends, however it ends."""
        ...


class LocalCall:
    """A call made within this process: cancelled by a flag, its callbacks run by end()."""

    def __init__(self) -> None:
        self._ended = threading.Event()
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[], None]] = []

    def is_active(self) -> bool:
        return not self._ended.is_set()

    def cancel(self) -> None:
        self._ended.set()

    def add_callback(self, callback: Callable[[], None]) -> bool:
        with self._lock:
            self._callbacks.append(callback)
        return True

    def end(self) -> None:
        """The call is over: run its callbacks (once)."""
        self._ended.set()
        with self._lock:
            callbacks, self._callbacks = self._callbacks, []
        for cb in callbacks:
            cb()


@dataclass(frozen=True)
class Caller:
    # The connection: gRPC's peer string (address and port), or the runtime and site.
    peer: str
    # The site id the carrier authenticated (the client certificate's CN); None on a
    # plaintext link. Checked only where the server requires identities (mutual TLS).
    identity: str | None = None
    call: CallControl = field(default_factory=LocalCall)
    # What reading a request stream raises once the peer went away mid-stream (over gRPC,
    # grpc.RpcError): the upload keeps what it committed, and the error goes on up.
    gone: tuple[type[BaseException], ...] = ()
    # The client certificate (PEM) the carrier verified, for the CRL; None on plaintext.
    certificate: bytes | None = None


def check_caller(caller: Caller, site_id: str, require_identity: bool) -> None:
    """Every request names its site first: an exact, bounded id, with mutual TLS the
    certificate's own."""
    check_site_id(site_id)
    if not require_identity:
        return
    cn = caller.identity
    if cn != site_id:
        raise FederationError(
            "PERMISSION_DENIED",
            "identity_mismatch",
            f"site id {site_id!r} does not match the client "
            f"certificate (CN {cn!r}); a site acts only as itself",
        )
