"""The operations HTTP endpoint of both daemons: ``/metrics``, ``/healthz``, ``/readyz``.

prometheus_client's ``start_http_server`` serves only the exposition, and orchestrators
(Kubernetes probes, load balancers) want liveness and readiness on the same port, so
this is a small ThreadingHTTPServer of our own. ``/healthz`` answers 200 while the
process serves requests at all; ``/readyz`` asks the daemon's readiness callable, which
returns ``(ready, why)``: 200 with ``ready`` or 503 with the reason, as text.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import structlog
from prometheus_client import CollectorRegistry
from prometheus_client.exposition import CONTENT_TYPE_LATEST, generate_latest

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
        path = self.path.split("?", 1)[0]
        if path == "/metrics":
            self._reply(200, generate_latest(self.server.registry), CONTENT_TYPE_LATEST)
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

    def _reply(self, code: int, body: bytes, ctype: str = "text/plain; charset=utf-8") -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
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
