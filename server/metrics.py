"""The server's Prometheus metrics, registered on an injected registry (never at import)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector


class ServerMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        # process_start_time_seconds (and memory, CPU, fds): the no-progress alert needs to
        # know how long the process has run (deploy/prometheus/alerts.yml).
        ProcessCollector(registry=registry)
        self.rounds_completed = Counter(
            "dvla_server_rounds_completed", "Rounds aggregated and checkpointed", registry=registry
        )
        self.round = Gauge(
            "dvla_server_round", "The current round (open or last completed)", registry=registry
        )
        self.round_duration = Histogram(
            "dvla_server_round_duration_seconds",
            "Wall time from round open to checkpoint",
            buckets=(0.1, 0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, 7200),
            registry=registry,
        )
        self.active_sites = Gauge(
            "dvla_server_active_sites", "Registered sites whose lease is live", registry=registry
        )
        self.selected_sites = Gauge(
            "dvla_server_selected_sites",
            "Sites selected for the open round (0 between rounds)",
            registry=registry,
        )
        self.transfer_bytes = Counter(
            "dvla_server_transfer_bytes",
            "Scope bytes moved, raw (uncompressed) and on the wire",
            ["direction", "encoding"],
            registry=registry,
        )
        self.aggregation_seconds = Histogram(
            "dvla_server_aggregation_seconds",
            "Time to fold a round's updates into the master",
            buckets=(0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 120),
            registry=registry,
        )
        self.updates_rejected = Counter(
            "dvla_server_updates_rejected",
            "Requests or uploads refused, by reason",
            ["reason"],
            registry=registry,
        )
        # The site label is bounded by the experiment's sites (data.partitioning).
        self.updates_excluded = Counter(
            "dvla_server_updates_excluded",
            "Committed updates left out of their round's fold, by site and reason "
            "(update_norm, nonfinite_fold)",
            ["site", "reason"],
            registry=registry,
        )
        self.updates_committed = Counter(
            "dvla_server_updates_committed",
            "Uploads verified and counted",
            ["kind"],
            registry=registry,
        )
        self.checkpoint_seconds = Histogram(
            "dvla_server_checkpoint_seconds",
            "Time to write and fsync a round checkpoint (successful writes)",
            buckets=(0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 120),
            registry=registry,
        )
        self.checkpoint_failures = Counter(
            "dvla_server_checkpoint_failures", "Checkpoint writes that failed", registry=registry
        )
        self.train_loss = Gauge(
            "dvla_server_train_loss",
            "Sample-weighted mean train loss of the last round",
            registry=registry,
        )
        # Differential privacy (server/privacy.py); they stay 0 in a run without it.
        self.privacy_epsilon = Gauge(
            "dvla_server_privacy_epsilon",
            "Epsilon the rounds so far have cost, at privacy.target_delta",
            registry=registry,
        )
        self.privacy_clip_norm = Gauge(
            "dvla_server_privacy_clip_norm",
            "L2 clip norm of the updates in the last round folded",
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
                "dvla_server_tls_certificate_expiry_timestamp_seconds",
                "notAfter of the server's TLS certificate, unix seconds",
                registry=self.registry,
            )
        self.tls_certificate_expiry.set(not_after_unix_s)
