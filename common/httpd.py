"""The operations HTTP endpoint of both daemons: ``/metrics``, ``/healthz``, ``/readyz``.

prometheus_client's ``start_http_server`` serves only the exposition, and orchestrators
(Kubernetes probes, load balancers) want liveness and readiness on the same port, so
this is a small ThreadingHTTPServer of our own; ``/metrics`` negotiates its format and
compression as prometheus_client's handler does. ``/healthz`` answers 200 while the
process serves requests at all; ``/readyz`` asks the daemon's readiness callable, which
returns ``(ready, why)``: 200 with ``ready`` or 503 with the reason, as text.
"""

from __future__ import annotations

import gzip
import socket
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

import structlog
from prometheus_client import CollectorRegistry
from prometheus_client.exposition import choose_encoder, gzip_accepted

log = structlog.get_logger("dvla.httpd")

# (ready, why): why is shown to the operator, e.g. "registering with the server".
Readiness = Callable[[], tuple[bool, str]]


def always_ready() -> tuple[bool, str]:
    return True, "ready"


class OpsServer(ThreadingHTTPServer):
    daemon_threads = True  # a stuck scraper must not keep the process from exiting

    def __init__(
        self, address: tuple[str, int], registry: CollectorRegistry, readiness: Readiness
    ) -> None:
        self.registry = registry
        self.readiness = readiness
        # An IPv6 listen address (``[::]:9100``) needs an IPv6 socket; TCPServer reads this.
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        super().__init__(address, _Handler)

    @property
    def port(self) -> int:
        return int(self.server_address[1])


class _Handler(BaseHTTPRequestHandler):
    server: OpsServer

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        path = url.path
        if path == "/metrics":
            self._metrics(parse_qs(url.query).get("name[]"))
        elif path == "/healthz":
            self._reply(200, b"ok\n")
        elif path == "/readyz":
            try:
                ready, why = self.server.readiness()
            except Exception as err:  # a broken probe says so instead of dropping the socket
                ready, why = False, f"readiness check failed: {err}"
            self._reply(200 if ready else 503, f"{why}\n".encode())
        else:
            self._reply(404, b"not found; try /metrics, /healthz or /readyz\n")

    def _metrics(self, names: list[str] | None) -> None:
        """The exposition as prometheus_client's own handler negotiates it: OpenMetrics
        when the Accept header asks for it (Prometheus does, for exemplars and created
        timestamps), else the text format (0.0.4 unless Accept names a later one); gzip
        when Accept-Encoding allows it; ``name[]`` restricts it to those metrics."""
        encoder, ctype = choose_encoder(self.headers.get("Accept", ""))
        registry = self.server.registry
        body = encoder(registry.restricted_registry(names) if names else registry)
        headers = {"Vary": "Accept, Accept-Encoding"}
        if gzip_accepted(self.headers.get("Accept-Encoding", "")):
            body = gzip.compress(body)
            headers["Content-Encoding"] = "gzip"
        self._reply(200, body, ctype, headers)

    def _reply(
        self,
        code: int,
        body: bytes,
        ctype: str = "text/plain; charset=utf-8",
        headers: dict[str, str] | None = None,
    ) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        # Scrapes every few seconds would drown the structured log; only errors go there.
        return

    def log_error(self, format: str, *args: object) -> None:
        log.warning("httpd.error", client=self.client_address[0], detail=format % args)


def start_ops_server(
    host: str, port: int, registry: CollectorRegistry, readiness: Readiness = always_ready
) -> OpsServer:
    """Bind ``host:port`` (0: a free port, read back with ``.port``) and serve in a thread;
    stop it with ``shutdown()`` then ``server_close()``."""
    httpd = OpsServer((host, port), registry, readiness)
    threading.Thread(target=httpd.serve_forever, name="dvla-httpd", daemon=True).start()
    return httpd


def write_final_metrics(path: str, registry: CollectorRegistry) -> OSError | None:
    """Write the final counters to ``path`` once the daemon stops; the error, if the write
    failed (logged as ``metrics.write_failed``), for ``diskfull.exit_after_cleanup``.

    It runs in the daemon's ``finally``: raising from there would replace the error the
    daemon is stopping on (a full disk fails a checkpoint, then this write too)."""
    from prometheus_client import write_to_textfile

    try:
        write_to_textfile(path, registry)
    except OSError as err:
        log.error("metrics.write_failed", path=path, error=str(err))
        return err
    return None
