"""grpc.health.v1 and reflection on a gRPC server, probed with the stock clients."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from dvla.server.health import FEDERATION_SERVICE, ServingState, add_health, begin_drain

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


def _serve(state: ServingState, reflection: bool) -> tuple[grpc.Server, grpc.Channel]:
    server = grpc.server(ThreadPoolExecutor(4))
    add_health(state, server, reflection=reflection)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    return server, grpc.insecure_channel(f"127.0.0.1:{port}")


@pytest.fixture
def probe() -> Iterator:  # type: ignore[type-arg]
    started: list[tuple[grpc.Server, grpc.Channel]] = []

    def make(state: ServingState, reflection: bool = False) -> grpc.Channel:
        started.append(_serve(state, reflection))
        return started[-1][1]

    yield make
    for server, channel in started:
        channel.close()
        server.stop(None)


def _status(channel: grpc.Channel, service: str) -> int:
    stub = health_pb2_grpc.HealthStub(channel)
    resp = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=10)
    return int(resp.status)


def test_not_serving_until_started_then_serving(probe) -> None:  # type: ignore[no-untyped-def]
    state = ServingState()
    channel = probe(state)
    assert FEDERATION_SERVICE == "dvla.v1.Federation"
    for service in ("", FEDERATION_SERVICE):
        assert _status(channel, service) == NOT_SERVING
    assert state.readiness()[0] is False
    state.serving()
    for service in ("", FEDERATION_SERVICE):
        assert _status(channel, service) == SERVING
    assert state.readiness() == (True, "serving")
    with pytest.raises(grpc.RpcError) as err:
        _status(channel, "dvla.v1.NoSuchService")
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_signal_drain_reports_not_serving_before_stopping(probe) -> None:  # type: ignore[no-untyped-def]
    state = ServingState()
    channel = probe(state)
    state.serving()
    seen_by_stop: list[int] = []

    def stop() -> None:  # what fed.stop is in the daemon: probes must already see the drain
        seen_by_stop.append(_status(channel, ""))

    begin_drain(state, stop, "stopping on SIGTERM")
    assert seen_by_stop == [NOT_SERVING]
    for service in ("", FEDERATION_SERVICE):
        assert _status(channel, service) == NOT_SERVING
    assert state.readiness() == (False, "draining: stopping on SIGTERM")
    state.serving()  # a drained server never serves again
    assert _status(channel, FEDERATION_SERVICE) == NOT_SERVING


def test_watch_streams_the_drain(probe) -> None:  # type: ignore[no-untyped-def]
    state = ServingState()
    channel = probe(state)
    state.serving()
    stub = health_pb2_grpc.HealthStub(channel)
    watch = stub.Watch(health_pb2.HealthCheckRequest(service=FEDERATION_SERVICE), timeout=10)
    assert next(watch).status == SERVING
    state.draining("stopping on SIGINT")
    assert next(watch).status == NOT_SERVING
    watch.cancel()


def _listed(channel: grpc.Channel) -> set[str]:
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    req = reflection_pb2.ServerReflectionRequest(list_services="")
    (resp,) = list(stub.ServerReflectionInfo(iter([req]), timeout=10))
    return {s.name for s in resp.list_services_response.service}


def test_reflection_lists_the_federation_only_when_asked(probe) -> None:  # type: ignore[no-untyped-def]
    listed = _listed(probe(ServingState(), reflection=True))
    assert {"dvla.v1.Federation", "grpc.health.v1.Health"} <= listed
    with pytest.raises(grpc.RpcError) as err:
        _listed(probe(ServingState(), reflection=False))
    assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED
