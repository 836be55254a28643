"""dvla-server: the aggregation server daemon."""

from __future__ import annotations

import argparse
import fcntl
import signal
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import structlog
from prometheus_client import CollectorRegistry

from dvla.common import __version__, exitcodes
from dvla.common.chunkwire import add_federation_servicer
from dvla.common.config import ConfigError, ExperimentConfig, load_config
from dvla.common.diskfull import disk_full, disk_full_message, exit_after_cleanup
from dvla.common.httpd import start_ops_server, write_final_metrics
from dvla.common.link_sizing import upload_window_for
from dvla.common.logs import configure_logging
from dvla.common.memory import tune_malloc
from dvla.common.partition import PartitionManifest
from dvla.common.readyfile import parse_hostport, write_ready_file
from dvla.common.shard import check_partition_matches
from dvla.common.state_layout import StateLayout
from dvla.common.tls import (
    Revocations,
    TlsError,
    add_transport_args,
    ca_certificate,
    check_plaintext,
    record_certificate_expiry,
    server_credentials,
)
from dvla.common.wire import server_options
from dvla.server.admission import Admission
from dvla.server.checkpoint import CheckpointError
from dvla.server.coordinator import Coordinator
from dvla.server.federation import Federation
from dvla.server.health import ServingState, add_health, begin_drain
from dvla.server.metrics import ServerMetrics
from dvla.server.pending_digest import DigestFailed
from dvla.server.scope import ScopeUnknown, expected_scope
from dvla.server.servicer import FederationServicer

log = structlog.get_logger("dvla.server")

# How long a server that met a full disk keeps its connections open after the refusal,
# for the refused site to read why (Federation.linger_after_halt).
HALT_LINGER_S = 1.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dvla-server", description=__doc__)
    p.add_argument("--config", required=True, help="experiment YAML file")
    p.add_argument(
        "--listen",
        default="127.0.0.1:50051",
        help="gRPC address HOST:PORT (port 0 picks a free port)",
    )
    p.add_argument(
        "--metrics-listen",
        default="127.0.0.1:0",
        help="Prometheus address HOST:PORT (port 0 picks a free port)",
    )
    p.add_argument(
        "--state-dir", required=True, help="checkpoints, spools and round metrics; reused to resume"
    )
    p.add_argument("--ready-file", help="JSON file written once the ports are bound")
    add_transport_args(
        p,
        files="server.crt, server.key",
        identity="sites must present a certificate of this CA",
        peer="serving",
    )
    p.add_argument(
        "--tls-crl",
        metavar="CRL_PEM",
        help="with --tls-dir: a certificate revocation list signed by the CA (PEM, "
        "`openssl ca -gencrl`); revoked sites are refused. Re-read on SIGHUP",
    )
    p.add_argument(
        "--bootstrap-site",
        metavar="SITE_ID",
        help="the site whose manifest and initial weights seed the federation, when the "
        "experiment does not define its scope (no scope_pin, not the numpy backend)",
    )
    p.add_argument(
        "--partition",
        metavar="PARTITION_JSON",
        help="the experiment's partition manifest (decent-vla run writes RUN/partition.json): "
        "served to the sites, each of which trains on its own entry; required when the "
        "experiment splits a dataset (data.repo_id, any scheme but site_owned)",
    )
    p.add_argument(
        "--reflection",
        action="store_true",
        help="serve gRPC server reflection (grpcurl, grpc_cli list the services)",
    )
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--version", action="version", version=f"dvla-server {__version__}")
    return p


class _StateLock:
    """One server per state directory: a second one would corrupt the checkpoints."""

    def __init__(self, state_dir: Path) -> None:
        self.f = open(StateLayout(state_dir).lock, "w")  # noqa: SIM115 (held for the process)
        try:
            fcntl.flock(self.f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(
                f"another dvla-server holds the state directory {state_dir}"
            ) from None


def _partition(exp: ExperimentConfig, args: argparse.Namespace) -> PartitionManifest | None:
    """The manifest the server hands out and holds sites to, checked against ``exp``."""
    scheme = exp.data.partitioning.scheme
    splits = exp.data.repo_id is not None and scheme != "site_owned"
    if args.partition is None:
        if splits:
            raise ConfigError(
                f"data.partitioning.scheme is {scheme!r}: each site trains on its share of "
                f"{exp.data.repo_id}, so the server needs the partition manifest: pass "
                "--partition PARTITION_JSON (decent-vla run writes RUN/partition.json), or "
                "use scheme site_owned when every site brings its own dataset"
            )
        return None
    if not splits:
        why = "scheme site_owned has no split" if scheme == "site_owned" else "no data.repo_id"
        raise ConfigError(f"--partition given, but the experiment splits no dataset ({why})")
    try:
        manifest = PartitionManifest.from_json(Path(args.partition).read_text())
        check_partition_matches(manifest, exp)
    except OSError as err:
        raise ConfigError(f"cannot read --partition {args.partition}: {err.strerror}") from None
    except ValueError as err:
        raise ConfigError(f"--partition {args.partition}: {err}") from None
    log.info("partition.loaded", sha256=manifest.sha256, scheme=scheme, sites=manifest.num_clients)
    return manifest


def _revocations(args: argparse.Namespace) -> Revocations | None:
    """The CRL of ``--tls-crl``, checked against the CA (TlsError: a usage error)."""
    if args.tls_crl is None:
        return None
    if args.tls_dir is None:
        raise TlsError("--tls-crl needs --tls-dir: a CRL revokes client certificates")
    return Revocations(Path(args.tls_crl), ca_certificate(Path(args.tls_dir)))


def _grpc_server(
    exp: ExperimentConfig,
    args: argparse.Namespace,
    fed: Federation,
    state: ServingState,
    admission: Admission,
) -> tuple[grpc.Server, str]:
    """The gRPC server with the Federation and health services, bound (not started)."""
    # Long polls and streams each hold a worker: size the pool for every site at once,
    # with room for peers that hold a stream until the stream guard cuts them off
    # (server/streams.py). Past maximum_concurrent_rpcs gRPC answers RESOURCE_EXHAUSTED
    # at once instead of queueing the call behind busy workers.
    workers = max(256, 8 * exp.num_clients + 64)
    # Unset, the upload window is the server's memory shared by the sites
    # (common/link_sizing.py): one HTTP/2 setting for every connection, fixed here.
    window = exp.transfer.upload_window_bytes or upload_window_for(exp.num_clients)
    log.info(
        "server.upload_window",
        upload_window_bytes=window,
        sized=exp.transfer.upload_window_bytes is None,
    )
    server = grpc.server(
        ThreadPoolExecutor(workers, thread_name_prefix="dvla-grpc"),
        options=server_options(window),
        maximum_concurrent_rpcs=workers - 8,
    )
    host, port = parse_hostport(args.listen)
    tls = args.tls_dir is not None
    if not tls:
        check_plaintext(host, args.insecure, args.insecure_remote, "dvla-server")
    servicer = FederationServicer(fed, __version__, require_identity=tls, admission=admission)
    servicer.guard.start()
    add_federation_servicer(servicer, server)
    add_health(state, server, reflection=args.reflection)
    bound = (
        server.add_secure_port(f"{host}:{port}", server_credentials(Path(args.tls_dir)))
        if tls
        else server.add_insecure_port(f"{host}:{port}")
    )
    if bound == 0:
        raise RuntimeError(f"cannot bind gRPC address {args.listen}")
    return server, f"{host}:{bound}"


def serve(exp: ExperimentConfig, args: argparse.Namespace) -> int:
    state_dir = Path(args.state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    _lock = _StateLock(state_dir)
    structlog.contextvars.bind_contextvars(experiment=exp.name)
    registry = CollectorRegistry()
    metrics = ServerMetrics(registry)
    if args.tls_dir is not None:
        record_certificate_expiry(Path(args.tls_dir) / "server.crt", metrics.certificate_expires)
    state = ServingState()
    # Up before the resume: liveness answers while a large checkpoint loads (not ready).
    mhost, mport = parse_hostport(args.metrics_listen)
    httpd = start_ops_server(mhost, mport, registry, state.readiness)
    try:
        # A seeded scope's initial digest (27 s at 1.62 B) runs beside the binding and the
        # resume; registrations wait for it (server/pending_digest.py).
        scope = expected_scope(exp, args.bootstrap_site, defer_digest=True)
        log.info(
            "scope.expected",
            source=scope.source,
            manifest_sha256=scope.manifest_sha256,
            num_params=scope.num_params,
            bootstrap_site=scope.bootstrap_site,
        )
        fed = Federation(exp, state_dir, metrics, scope=scope, partition=_partition(exp, args))
        code = _run(exp, args, fed, state, httpd.port)
    finally:
        httpd.shutdown()
        httpd.server_close()
        # The final counters, for operators and tests, after the scrape endpoint is gone.
        # Its failure never replaces the error the server stops on (common/diskfull.py).
        failed = write_final_metrics(str(StateLayout(state_dir).metrics), registry)
    return exit_after_cleanup(code, failed)


def _run(
    exp: ExperimentConfig,
    args: argparse.Namespace,
    fed: Federation,
    state: ServingState,
    metrics_port: int,
) -> int:
    tls = args.tls_dir is not None
    failed: list[DigestFailed] = []
    if fed.scope.pending is not None:

        def on_digest_failure(err: DigestFailed) -> None:
            failed.append(err)
            begin_drain(state, fed.stop, "the experiment's initial digest failed")

        fed.scope.pending.on_failure(on_digest_failure)
    admission = Admission.of(exp, fed.partition, tls, _revocations(args))
    server, grpc_address = _grpc_server(exp, args, fed, state, admission)
    server.start()
    state.serving()
    mhost, _ = parse_hostport(args.metrics_listen)
    metrics_address = f"{mhost}:{metrics_port}"
    if args.ready_file:
        write_ready_file(
            Path(args.ready_file),
            grpc_address=grpc_address,
            metrics_address=metrics_address,
            state_dir=str(fed.state_dir),
        )
    log.info(
        "server.started",
        grpc_address=grpc_address,
        metrics_address=metrics_address,
        transport="plaintext" if args.tls_dir is None else "mutual-tls",
        completed_rounds=fed.completed,
        total_rounds=fed.total_rounds,
    )

    def on_signal(signum: int, _frame: object) -> None:
        name = signal.Signals(signum).name
        log.info("server.signal", signal=name)
        begin_drain(state, fed.stop, f"stopping on {name}")

    def on_hup(_signum: int, _frame: object) -> None:
        log.info("server.signal", signal="SIGHUP")
        # Off the signal handler: the reload takes the federation's lock, which the main
        # thread may hold where the signal lands.
        threading.Thread(target=admission.reload, name="dvla-crl-reload", daemon=True).start()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGHUP, on_hup)
    try:
        outcome = Coordinator(fed).run()
    finally:
        state.draining("shutting down")
        fed.stop()  # long polls answer now, not at their deadline (a failed checkpoint)
        fed.linger_after_halt(HALT_LINGER_S)
        server.stop(grace=2.0).wait()
    if fed.halted is not None:  # a request met a full disk: exit 6 (main)
        raise fed.halted
    if failed:  # the server cannot check any registrant: exit 1 with why (main)
        raise failed[0]
    if outcome.done:
        log.info("server.stopped", reason=outcome.reason)
        return exitcodes.OK
    log.info("server.stopped", reason=outcome.reason, completed_rounds=fed.completed)
    print(
        f"dvla-server: interrupted after round {fed.completed} of {fed.total_rounds}; "
        f"restart on {fed.state_dir} to resume",
        file=sys.stderr,
    )
    return exitcodes.INTERRUPTED


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    tune_malloc()
    try:
        exp = load_config(args.config)
        return serve(exp, args)
    except (ConfigError, TlsError, ScopeUnknown) as err:
        print(f"dvla-server: {err}", file=sys.stderr)
        return exitcodes.USAGE
    except CheckpointError as err:
        print(f"dvla-server: {err}", file=sys.stderr)
        return exitcodes.CHECKPOINT_FAILED
    except (RuntimeError, ValueError, OSError) as err:
        full = disk_full(err)  # anywhere: a spool, a record, the round log, the metrics file
        if full is not None:
            print(f"dvla-server: {disk_full_message(full, args.state_dir)}", file=sys.stderr)
            return exitcodes.CHECKPOINT_FAILED
        print(f"dvla-server: {err}", file=sys.stderr)
        return exitcodes.FAILURE


if __name__ == "__main__":
    sys.exit(main())
