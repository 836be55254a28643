"""The site's Prometheus metrics, registered on an injected registry (never at import)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, ProcessCollector


class ClientMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        # process_start_time_seconds (and memory, CPU, fds): the no-progress alert needs to
        # know how long the process has run (deploy/prometheus/alerts.yml).
        ProcessCollector(registry=registry)
        self.round = Gauge("dvla_client_round", "Round the site works on", registry=registry)
        self.rounds_completed = Counter(
            "dvla_client_rounds_completed",
            "Rounds whose update the server accepted",
            registry=registry,
        )
        self.train_loss = Gauge(
            "dvla_client_train_loss", "Mean train loss of the last round", registry=registry
        )
        self.val_loss = Gauge(
            "dvla_client_val_loss",
            "Mean loss on the site's hold-out episodes, last round (NaN: none measured)",
            registry=registry,
        )
        # NaN, not 0: a dashboard draws a gap where a backend measures no validation loss.
        self.val_loss.set(float("nan"))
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
        # Registered only under TLS: a plaintext daemon has no certificate, and a 0 here
        # would read as "expired" to the expiry alert.
        self.tls_certificate_expiry: Gauge | None = None
        for d in ("up", "down"):
            for e in ("raw", "wire"):
                self.transfer_bytes.labels(direction=d, encoding=e)

    def certificate_expires(self, not_after_unix_s: float) -> None:
        if self.tls_certificate_expiry is None:
            self.tls_certificate_expiry = Gauge(
                "dvla_client_tls_certificate_expiry_timestamp_seconds",
                "notAfter of the site's TLS certificate, unix seconds",
                registry=self.registry,
            )
        self.tls_certificate_expiry.set(not_after_unix_s)
