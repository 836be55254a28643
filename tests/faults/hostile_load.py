"""Hostile connections held open against a server while honest sites federate (issue 13,
item 2): used by the fault suite and by bench/hostile.py.

Three kinds, each on its own TCP connection, re-opened whenever the server cuts it off
(so the load stays on for the whole run):
- idle: an HTTP/2 connection with one Upload stream that never sends a message;
- half-open: a TCP connection that never starts HTTP/2 (no preface, no TLS hello);
- dribbling: a TCP connection that sends the HTTP/2 preface one byte at a time.
"""

from __future__ import annotations

import itertools
import socket
import threading
from collections import Counter
from collections.abc import Iterator

import grpc

from dvla.common.chunkwire import federation_stub
from dvla.v1 import federation_pb2 as pb

_IDS = itertools.count()  # a unique channel argument per idle connection
_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"


class HostileLoad:
    def __init__(
        self, address: str, idle: int = 40, half_open: int = 40, dribbling: int = 20
    ) -> None:
        self.address = address
        host, port = address.rsplit(":", 1)
        self._sock_addr = (host, int(port))
        self.kinds = {"idle": idle, "half-open": half_open, "dribbling": dribbling}
        self.cut = Counter[str]()  # connections the server closed or streams it cancelled
        self.codes = Counter[str]()  # how the idle streams ended, by status code
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()

    def __enter__(self) -> HostileLoad:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def connections(self) -> int:
        return sum(self.kinds.values())

    def start(self) -> None:
        runs = {"idle": self._idle, "half-open": self._half_open, "dribbling": self._dribble}
        for kind, n in self.kinds.items():
            for _ in range(n):
                t = threading.Thread(target=runs[kind], daemon=True, name=f"hostile-{kind}")
                t.start()
                self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=30)

    def _count(self, kind: str) -> None:
        with self._lock:
            self.cut[kind] += 1

    def _idle(self) -> None:
        # Channels of one process share a connection when their arguments match: a unique
        # argument gives each idle stream a connection of its own.
        options = [
            ("grpc.use_local_subchannel_pool", 1),
            ("dvla.test.connection", next(_IDS)),
        ]
        with grpc.insecure_channel(self.address, options=options) as channel:
            stub = federation_stub(channel)

            def silent() -> Iterator[pb.UploadRequest]:
                self._stop.wait()
                yield from ()

            while not self._stop.is_set():
                fut = stub.Upload.future(silent(), timeout=3600)
                done = threading.Event()
                fut.add_done_callback(lambda _f, done=done: done.set())
                while not done.wait(0.2):
                    if self._stop.is_set():
                        fut.cancel()
                        return
                err = fut.exception()
                with self._lock:
                    self.codes[err.code().name if err else "OK"] += 1
                if err is not None and err.code() == grpc.StatusCode.CANCELLED:
                    self._count("idle")  # the server cut it off
                self._stop.wait(0.1)  # then straight back, as a persistent attacker would

    def _connect(self) -> socket.socket | None:
        try:
            return socket.create_connection(self._sock_addr, timeout=5)
        except OSError:
            self._stop.wait(0.5)
            return None

    def _half_open(self) -> None:
        self._raw("half-open", dribble=False)

    def _dribble(self) -> None:
        self._raw("dribbling", dribble=True)

    def _raw(self, kind: str, dribble: bool) -> None:
        """A TCP connection that never starts HTTP/2, or sends its preface a byte every
        half second; re-opened whenever the server closes it."""
        while not self._stop.is_set():
            s = self._connect()
            if s is None:
                continue
            with s:
                s.settimeout(0.5)
                i = 0
                while not self._stop.is_set():
                    try:
                        if dribble:
                            s.send(_PREFACE[i % len(_PREFACE) : i % len(_PREFACE) + 1])
                            i += 1
                        if s.recv(4096) == b"":
                            self._count(kind)  # the server closed it
                            break
                    except TimeoutError:
                        continue
                    except OSError:
                        self._count(kind)
                        break
