"""The server's serving state, seen by gRPC health checks and by ``/readyz``.

One object owns it so the two probes never disagree: ``grpc.health.v1.Health`` on the
gRPC port (what gRPC-aware load balancers and ``grpc_health_probe`` ask) and the HTTP
readiness of the metrics port (what plain HTTP probes ask). The phases run one way:
starting (the resume loads the checkpoint) -> serving -> draining (a signal, or the
experiment ended); a drained server never serves again.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from dvla.v1 import federation_pb2 as pb

FEDERATION_SERVICE = pb.DESCRIPTOR.services_by_name["Federation"].full_name
# "" is the whole server: probes that name no service ask about it.
SERVICES = ("", FEDERATION_SERVICE)


class ServingState:
    def __init__(self) -> None:
        self.health = health.HealthServicer()
        self._lock = threading.Lock()
        self._phase = "starting"
        self._why = "loading the experiment and resuming from the last checkpoint"
        self._set(health_pb2.HealthCheckResponse.NOT_SERVING)

    def _set(self, status: int) -> None:
        for name in SERVICES:
            self.health.set(name, status)

    def serving(self) -> None:
        with self._lock:
            if self._phase != "starting":
                return  # a signal during start-up: stay drained
            self._phase, self._why = "serving", "serving"
        self._set(health_pb2.HealthCheckResponse.SERVING)

    def draining(self, why: str) -> None:
        with self._lock:
            if self._phase == "draining":
                return
            self._phase, self._why = "draining", f"draining: {why}"
        # enter_graceful_shutdown freezes the status, so nothing can flip it back.
        self.health.enter_graceful_shutdown()

    def readiness(self) -> tuple[bool, str]:
        """For ``/readyz``: the same answer as the gRPC health check of ""."""
        with self._lock:
            return self._phase == "serving", self._why


def begin_drain(state: ServingState, stop: Callable[[], None], why: str) -> None:
    """What SIGTERM/SIGINT do: report NOT_SERVING first, so that probes and balancers stop
    sending work before the federation stops answering, then stop it."""
    state.draining(why)
    stop()


def add_health(
    state: ServingState, server: grpc.Server, reflection: bool = False
) -> tuple[str, ...]:
    """Serve ``grpc.health.v1.Health`` (and, with ``reflection``, server reflection, so
    that grpcurl and grpc_cli list the services); the service names served."""
    health_pb2_grpc.add_HealthServicer_to_server(state.health, server)
    names: tuple[str, ...] = (FEDERATION_SERVICE, health.SERVICE_NAME)
    if reflection:
        from grpc_reflection.v1alpha import reflection as refl

        names = (*names, refl.SERVICE_NAME)
        refl.enable_server_reflection(names, server)
    return names
