"""The site's Prometheus metrics, registered on an injected registry (never at import)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge


class ClientMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.round = Gauge("dvla_client_round", "Round the site works on", registry=registry)
        self.rounds_completed = Counter(
            "dvla_client_rounds_completed",
            "Rounds whose update the server accepted",
            registry=registry,
        )
        self.train_loss = Gauge(
            "dvla_client_train_loss", "Mean train loss of the last round", registry=registry
        )
        self.steps_per_second = Gauge(
            "dvla_client_steps_per_second",
            "Local optimizer steps per second, last round",
            registry=registry,
        )
        self.train_seconds = Gauge(
            "dvla_client_train_seconds",
            "Wall time of the last round's local training",
            registry=registry,
        )
        self.transfer_bytes = Counter(
            "dvla_client_transfer_bytes",
            "Scope bytes moved, raw and on the wire",
            ["direction", "encoding"],
            registry=registry,
        )
        self.reconnects = Counter(
            "dvla_client_reconnects",
            "Times the site re-registered or retried after an error",
            registry=registry,
        )
        for d in ("up", "down"):
            for e in ("raw", "wire"):
                self.transfer_bytes.labels(direction=d, encoding=e)
