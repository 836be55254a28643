"""A TCP proxy on 127.0.0.1 that breaks the link between a site and the server on cue.

Threads, one pair per connection (bounded by ``max_connections``). It forwards bytes as
they come and counts them per direction ("up": site -> server, "down": server -> site). A
fault is armed for one direction and fires once that many more bytes have gone through:

- ``cut_after``: forward exactly up to the mark, then reset every open connection (RST),
  as a dropped link does. New connections are accepted again at once.
- ``stall_after``: forward up to the mark, then hold that direction: later bytes are read
  (so a peer that dies is noticed) and kept, up to ``hold_limit_bytes``, until
  ``release()`` sends them on, or ``reset()`` drops them with the connections. The
  connection stays open meanwhile, as a link that hangs does.

Loopback only: the upstream must be a 127.0.0.1 / localhost address.
"""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

DIRECTIONS = ("up", "down")


@dataclass
class _Conn:
    client: socket.socket
    upstream: socket.socket
    held: dict[str, bytearray] = field(default_factory=lambda: {d: bytearray() for d in DIRECTIONS})
    # One sender per direction at a time: the pump, or release() flushing held bytes.
    send_locks: dict[str, threading.Lock] = field(
        default_factory=lambda: {d: threading.Lock() for d in DIRECTIONS}
    )
    closed: bool = False

    def close(self, reset: bool = False) -> None:
        self.closed = True
        for s in (self.client, self.upstream):
            try:
                if reset:  # RST instead of FIN: the peer sees a broken link
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            with contextlib.suppress(OSError):
                s.close()


@dataclass
class Fired:
    kind: str  # "cut" | "stall"
    direction: str
    at_bytes: int  # total bytes forwarded in that direction when it fired
    monotonic: float


class Proxy:
    def __init__(
        self,
        upstream: str,
        name: str = "proxy",
        max_connections: int = 32,
        hold_limit_bytes: int = 16 << 20,
    ) -> None:
        host, _, port = upstream.rpartition(":")
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"the fault proxy is for loopback only, got upstream {upstream!r}")
        self.upstream = ("127.0.0.1", int(port))
        self.name = name
        self.max_connections = max_connections
        self.hold_limit = hold_limit_bytes
        self.forwarded = {d: 0 for d in DIRECTIONS}
        self.connections_accepted = 0
        self.fired: list[Fired] = []
        self._cond = threading.Condition()
        self._conns: list[_Conn] = []
        self._threads: list[threading.Thread] = []
        self._trigger: tuple[str, str, int] | None = None  # (kind, direction, at total)
        self._stalled: set[str] = set()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self._closing = False
        self._spawn(self._accept_loop, "accept")

    # ------------------------------------------------------------------ faults
    def cut_after(self, direction: str, nbytes: int) -> None:
        self._arm("cut", direction, nbytes)

    def stall_after(self, direction: str, nbytes: int) -> None:
        self._arm("stall", direction, nbytes)

    def _arm(self, kind: str, direction: str, nbytes: int) -> None:
        assert direction in DIRECTIONS and nbytes >= 0
        with self._cond:
            self._trigger = (kind, direction, self.forwarded[direction] + nbytes)

    def wait_fired(self, timeout_s: float) -> Fired:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self.fired:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(
                        f"{self.name}: armed fault did not fire within "
                        f"{timeout_s:.0f} s (forwarded {self.forwarded})"
                    )
                self._cond.wait(left)
            return self.fired[-1]

    def release(self) -> None:
        """Forward what a stall held back and stop stalling."""
        with self._cond:
            self._stalled.clear()
            conns = list(self._conns)
            self._cond.notify_all()
        for c in conns:
            for d in DIRECTIONS:
                with c.send_locks[d]:
                    data, c.held[d] = bytes(c.held[d]), bytearray()
                    if data and not c.closed:
                        self._send(c, d, data)

    def reset(self) -> None:
        """Drop what a stall held back, reset every open connection, stop stalling (the
        hung link is gone; the peers reconnect through the proxy)."""
        with self._cond:
            self._stalled.clear()
            self._trigger = None
            conns = list(self._conns)
            for c in conns:
                for d in DIRECTIONS:
                    c.held[d] = bytearray()
            self._cond.notify_all()
        for c in conns:
            c.close(reset=True)

    def close(self) -> None:
        with self._cond:
            self._closing = True
            conns = list(self._conns)
            self._cond.notify_all()
        # shutdown wakes the thread blocked in accept(); close alone does not
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)
        self._listener.close()
        for c in conns:
            c.close()
        for t in self._threads:
            t.join(timeout=5)

    # ------------------------------------------------------------------ plumbing
    def _spawn(self, fn, what: str, *args: object) -> None:  # type: ignore[no-untyped-def]
        t = threading.Thread(target=fn, args=args, name=f"{self.name}-{what}", daemon=True)
        self._threads.append(t)
        t.start()

    def _accept_loop(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return  # closed
            with self._cond:
                live = [c for c in self._conns if not c.closed]
                self._conns = live
                if self._closing or len(live) >= self.max_connections:
                    client.close()
                    continue
            try:
                upstream = socket.create_connection(self.upstream, timeout=5)
                upstream.settimeout(None)
            except OSError:
                client.close()  # the server is down: the site sees a refused link
                continue
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Conn(client, upstream)
            with self._cond:
                self._conns.append(conn)
                self.connections_accepted += 1
            self._spawn(self._pump, "up", conn, "up", client, upstream)
            self._spawn(self._pump, "down", conn, "down", upstream, client)

    def _send(self, conn: _Conn, direction: str, data: bytes) -> None:
        dst = conn.upstream if direction == "up" else conn.client
        try:
            dst.sendall(data)
        except OSError:
            conn.close()
            return
        with self._cond:
            self.forwarded[direction] += len(data)

    def _admit(self, conn: _Conn, direction: str, data: bytes) -> tuple[bytes, str | None]:
        """Split ``data`` into what goes now and what is held; say whether to cut."""
        with self._cond:
            if direction in self._stalled:
                conn.held[direction] += data
                return b"", None
            trig = self._trigger
            if trig is None or trig[1] != direction:
                return data, None
            kind, _, at = trig
            room = at - self.forwarded[direction]
            if room >= len(data):
                return data, None
            now, rest = data[: max(0, room)], data[max(0, room) :]
            self._trigger = None
            self.fired.append(Fired(kind, direction, at, time.monotonic()))
            self._cond.notify_all()
            if kind == "stall":
                self._stalled.add(direction)
                conn.held[direction] += rest
                return now, None
            return now, "cut"

    def _pump(self, conn: _Conn, direction: str, src: socket.socket, dst: socket.socket) -> None:
        try:
            while not conn.closed:
                data = src.recv(65536)
                if not data:
                    break
                with conn.send_locks[direction]:
                    now, action = self._admit(conn, direction, data)
                    if now:
                        self._send(conn, direction, now)
                if action == "cut":
                    self._cut_all()
                    return
                with self._cond:  # a stall holding too much stops reading (back-pressure)
                    while (
                        len(conn.held[direction]) > self.hold_limit
                        and not conn.closed
                        and direction in self._stalled
                    ):
                        self._cond.wait(1.0)
        except OSError:
            pass
        finally:
            conn.close()

    def _cut_all(self) -> None:
        with self._cond:
            conns = list(self._conns)
        for c in conns:
            c.close(reset=True)
