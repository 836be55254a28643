"""A link emulator for the benches: a userspace TCP relay on loopback with a rate and a
one-way delay (kernel netem is not available here; FACTS.md "Deployment tools").

    relay = LinkEmulator("127.0.0.1:50051", rate_bps=100e6, delay_s=0.040)
    relay.start()            # relay.address: where a client dials instead
    ...
    relay.stop()

Each accepted connection is relayed both ways through a model of one link direction:
bytes are serialised at ``rate_bps`` (a byte leaves the sender's end of the wire no
sooner than the previous ones allow) and arrive ``delay_s`` after they left, so a
round trip costs ``2 * delay_s`` plus serialisation, and a bulk transfer runs at the
rate once its window covers the bandwidth-delay product. The queue in front of the
wire is unbounded: TCP's own flow control (the receiver's window) and HTTP/2's decide
how much is in flight, as on a real path.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections import deque

_PIECE = 256 * 1024  # bytes read at a time: 2 ms of wire at 1 Gbit/s


class _Direction:
    """One direction of one connection: read, delay, pace, write."""

    def __init__(self, src: socket.socket, dst: socket.socket, rate: float, delay: float) -> None:
        self.src, self.dst, self.rate, self.delay = src, dst, rate, delay
        self.q: deque[tuple[float, bytes]] = deque()
        self.cv = threading.Condition()
        self.closed = False
        self.wire_free_at = 0.0
        self.bytes = 0

    def read(self) -> None:
        try:
            while data := self.src.recv(_PIECE):
                now = time.monotonic()
                # Serialisation: this piece is on the wire once the previous ones are.
                start = max(now, self.wire_free_at)
                self.wire_free_at = start + len(data) * 8 / self.rate
                with self.cv:
                    self.q.append((self.wire_free_at + self.delay, data))
                    self.cv.notify()
        except OSError:
            pass
        with self.cv:
            self.closed = True
            self.cv.notify()

    def write(self) -> None:
        try:
            while True:
                with self.cv:
                    while not self.q and not self.closed:
                        self.cv.wait()
                    if not self.q:
                        break
                    due, data = self.q.popleft()
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)  # the emulated wire: bytes arrive when they would
                self.dst.sendall(data)
                self.bytes += len(data)
        except OSError:
            pass
        with contextlib.suppress(OSError):
            self.dst.shutdown(socket.SHUT_WR)


class LinkEmulator:
    def __init__(self, target: str, rate_bps: float, delay_s: float) -> None:
        host, port = target.rsplit(":", 1)
        self.target = (host, int(port))
        self.rate, self.delay = rate_bps, delay_s
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self._threads: list[threading.Thread] = []
        self._socks: list[socket.socket] = []
        self._stop = threading.Event()
        self.bytes_up = self.bytes_down = 0  # client -> target, target -> client
        self._dirs: list[tuple[str, _Direction]] = []

    def start(self) -> LinkEmulator:
        t = threading.Thread(target=self._accept, daemon=True, name="link-accept")
        t.start()
        self._threads.append(t)
        return self

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._socks += [client, upstream]
            for name, d in (
                ("up", _Direction(client, upstream, self.rate, self.delay)),
                ("down", _Direction(upstream, client, self.rate, self.delay)),
            ):
                self._dirs.append((name, d))
                for fn in (d.read, d.write):
                    th = threading.Thread(target=fn, daemon=True, name=f"link-{name}")
                    th.start()
                    self._threads.append(th)

    def moved(self) -> tuple[int, int]:
        """Bytes delivered so far: (client -> target, target -> client)."""
        up = sum(d.bytes for n, d in self._dirs if n == "up")
        return up, sum(d.bytes for n, d in self._dirs if n == "down")

    def stop(self) -> None:
        self._stop.set()
        self._listener.close()
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()
