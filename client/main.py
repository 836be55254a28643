"""dvla-client: a site daemon that fine-tunes its local policy in a federation."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import grpc
import structlog
from prometheus_client import CollectorRegistry

from dvla.client.ranks import RankLost
from dvla.common import __version__, exitcodes
from dvla.common.config import ConfigError, ExperimentConfig, parse_config
from dvla.common.diskfull import disk_full, disk_full_message, exit_after_cleanup
from dvla.common.httpd import start_ops_server, write_final_metrics
from dvla.common.logs import configure_logging
from dvla.common.memory import tune_malloc
from dvla.common.partition import ClientPartition, PartitionManifest
from dvla.common.readyfile import parse_hostport, write_ready_file
from dvla.common.tls import (
    TlsError,
    add_transport_args,
    check_plaintext,
    record_certificate_expiry,
    site_credentials,
)
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS, client_channel_options
from dvla.v1 import federation_pb2 as pb

if TYPE_CHECKING:  # heavy at run time (the backends); imported where they are used
    from collections.abc import Callable

    from dvla.client.metrics import ClientMetrics
    from dvla.client.site import SiteDaemon
    from dvla.client.transport import GrpcTransport, SiteTransport

log = structlog.get_logger("dvla.client")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dvla-client", description=__doc__)
    p.add_argument("--server", required=True, help="aggregation server HOST:PORT")
    p.add_argument("--site-id", required=True, help="this site's id (letters, digits, _.-)")
    p.add_argument(
        "--state-dir",
        required=True,
        help="spool, personal parameters and progress; reused on restart",
    )
    p.add_argument(
        "--data",
        help="LeRobotDataset repo id or local path of this site's data "
        "(default: the experiment's data.repo_id)",
    )
    p.add_argument(
        "--partition",
        help="partition manifest JSON; by default the one the server serves with the "
        "experiment. Given here, it must agree with the server's entry for this site",
    )
    p.add_argument(
        "--metrics-listen",
        default="127.0.0.1:0",
        help="Prometheus address HOST:PORT (port 0 picks a free port)",
    )
    p.add_argument("--ready-file", help="JSON file written once the metrics port is bound")
    add_transport_args(
        p,
        files="site.crt, site.key",
        identity="the certificate's name must be --site-id",
        peer="to the server",
    )
    p.add_argument(
        "--retry-budget-s",
        type=float,
        default=600.0,
        help="seconds to keep retrying an unreachable server (default 600)",
    )
    p.add_argument(
        "--processes",
        type=_processes,
        default=1,
        metavar="N",
        help="train as N data-parallel processes (lerobot backend; one GPU each on CUDA, "
        "gloo on CPU); backend.batch_size is split over them (default 1)",
    )
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.add_argument("--version", action="version", version=f"dvla-client {__version__}")
    return p


def _processes(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= 64:
        raise argparse.ArgumentTypeError(f"{text!r} is not a process count from 1 to 64")
    return n


def start_ranks(args: argparse.Namespace, exp: ExperimentConfig, data, state_dir: Path):  # type: ignore[no-untyped-def]
    """Ranks 1..N-1 of a multi-process site (client/ranks.py), or None for one process."""
    if args.processes == 1:
        return None
    from dvla.common.config import LerobotBackendConfig

    cfg = exp.backend
    if not isinstance(cfg, LerobotBackendConfig):
        raise ConfigError(
            f"--processes {args.processes}: only the lerobot backend trains as several "
            f"processes; this experiment's backend is {cfg.name!r} (use --processes 1)"
        )
    from dvla.client.backends.lerobot_backend import resolve_device
    from dvla.client.backends.lerobot_recipe import lerobot_batch_size
    from dvla.client.ranks import RankGroup

    batch = cfg.batch_size if cfg.batch_size is not None else lerobot_batch_size()
    if batch % args.processes:
        raise ConfigError(
            f"--processes {args.processes}: backend.batch_size is {batch}, the batch of one "
            "optimizer step at the site, split evenly over its processes; use a process "
            f"count that divides {batch}, or a batch_size that is a multiple of {args.processes}"
        )

    try:
        device = resolve_device(cfg.device)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if device == "cuda":
        import torch

        if torch.cuda.device_count() < args.processes:
            raise ConfigError(
                f"--processes {args.processes} on CUDA needs a GPU per process; torch sees "
                f"{torch.cuda.device_count()}"
            )
    return RankGroup(
        args.processes,
        exp.canonical_json(),
        args.site_id,
        state_dir,
        data,
        device,
        cfg.torch_threads,
    )


def fetch_experiment(transport: SiteTransport, site_id: str, budget_s: float) -> ExperimentConfig:
    """Ask the server what the experiment is, waiting for it to come up."""
    return fetch_served(transport, site_id, budget_s)[0]


def redial_for(
    exp: ExperimentConfig,
    transport: GrpcTransport,
    dial: Callable[[list[tuple[str, int]]], grpc.Channel],
) -> GrpcTransport:
    """The transport a site carries on with once it knows the experiment: where the
    experiment fixes the download window (transfer.download_window_bytes), a new channel
    dialled with it (a channel's options are set when it is made), else ``transport``,
    which sizes the window from the path it measures (common/link_sizing.py)."""
    from dvla.client.transport import GrpcTransport

    window = exp.transfer.download_window_bytes
    if window is None:
        transport.adapt_download_window(dial)
        return transport
    transport.close()
    log.info("site.redialed", download_window_bytes=window)
    return GrpcTransport(dial(client_channel_options(window)))


def fetch_served(
    transport: SiteTransport, site_id: str, budget_s: float
) -> tuple[ExperimentConfig, PartitionManifest | None]:
    """The experiment and its partition manifest, as the server serves them."""
    from dvla.client.transport import TransportError

    deadline = time.monotonic() + budget_s
    while True:
        try:
            resp = transport.get_experiment(
                pb.GetExperimentRequest(site_id=site_id, software_version=__version__),
                deadline - time.monotonic(),
            )
            break
        except TransportError as err:
            if err.code != "DEADLINE_EXCEEDED" or time.monotonic() > deadline:
                raise
    return served_experiment(resp)


def served_experiment(
    resp: pb.GetExperimentResponse,
) -> tuple[ExperimentConfig, PartitionManifest | None]:
    """The experiment and partition of a GetExperiment answer, checked."""
    exp = parse_config(json.loads(resp.config_json), f"experiment from server ({resp.experiment})")
    if not resp.partition_json:
        return exp, None
    try:
        return exp, PartitionManifest.from_json(resp.partition_json)
    except ValueError as err:
        raise ConfigError(f"the server's partition manifest cannot be used: {err}") from None


def _own_entry(manifest: PartitionManifest, site_id: str, where: str) -> ClientPartition:
    try:
        return manifest.client(site_id)
    except KeyError as err:
        raise ConfigError(f"{where}: {err.args[0]}") from None


def site_data(args: argparse.Namespace, served: PartitionManifest | None = None):  # type: ignore[no-untyped-def]
    """This site's share: its entry of the served partition (or of --partition)."""
    from dvla.client.backends import SiteData

    entry = None if served is None else _own_entry(served, args.site_id, "the server's partition")
    if args.partition:
        try:
            local = PartitionManifest.from_json(Path(args.partition).read_text())
        except (OSError, ValueError) as err:
            raise ConfigError(f"cannot read partition manifest {args.partition}: {err}") from None
        mine = _own_entry(local, args.site_id, f"partition manifest {args.partition}")
        if entry is not None and mine.sha256 != entry.sha256:
            raise ConfigError(
                f"partition manifest {args.partition} gives {args.site_id} another share "
                f"(entry {mine.sha256[:16]}) than the server's (entry {entry.sha256[:16]}); "
                "drop --partition to use the server's"
            )
        entry = mine
    if entry is None:
        return SiteData(source=args.data)
    return SiteData(
        source=args.data,
        episodes=list(entry.train_episodes),
        val_episodes=list(entry.val_episodes) or None,
    )


class SiteReadiness:
    """``/readyz`` of a site: ready while it holds a session with the server (it lost it
    when the server restarted or became unreachable) and is not stopping."""

    def __init__(self) -> None:
        self.daemon: SiteDaemon | None = None  # once the backend is built
        self.stopping = False

    def __call__(self) -> tuple[bool, str]:
        if self.stopping:
            return False, "stopping"
        if self.daemon is None:
            return False, "fetching the experiment and building the policy backend"
        if self.daemon.session is None:
            return False, "registering with the server"
        return True, "registered with the server"


def run(args: argparse.Namespace) -> int:
    from dvla.client.metrics import ClientMetrics

    state_dir = Path(args.state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    structlog.contextvars.bind_contextvars(site=args.site_id)
    registry = CollectorRegistry()
    metrics = ClientMetrics(registry)
    if args.tls_dir:
        record_certificate_expiry(Path(args.tls_dir) / "site.crt", metrics.certificate_expires)
    readiness = SiteReadiness()
    mhost, mport = parse_hostport(args.metrics_listen)
    httpd = start_ops_server(mhost, mport, registry, readiness)
    try:
        if args.ready_file:
            write_ready_file(
                Path(args.ready_file),
                metrics_address=f"{mhost}:{httpd.port}",
                site_id=args.site_id,
            )
        code = _serve(args, state_dir, metrics, readiness)
    finally:
        readiness.stopping = True
        httpd.shutdown()
        httpd.server_close()
        # Its failure never replaces the error the site stops on (common/diskfull.py).
        failed = write_final_metrics(str(state_dir / "metrics.prom"), registry)
    return exit_after_cleanup(code, failed)


def _serve(
    args: argparse.Namespace, state_dir: Path, metrics: ClientMetrics, readiness: SiteReadiness
) -> int:
    from dvla.client.transport import GrpcTransport

    host, _ = parse_hostport(args.server)
    if not args.tls_dir:
        check_plaintext(host, args.insecure, args.insecure_remote, "dvla-client")

    def dial(options: list[tuple[str, int]]) -> grpc.Channel:
        if args.tls_dir:
            creds = site_credentials(Path(args.tls_dir))
            return grpc.secure_channel(args.server, creds, options=options)
        return grpc.insecure_channel(args.server, options=options)

    transport = GrpcTransport(dial(CLIENT_CHANNEL_OPTIONS))
    exp, served = fetch_served(transport, args.site_id, args.retry_budget_s)
    transport = redial_for(exp, transport, dial)
    # An upload that moves nothing this long is cancelled and resumed (a stalled link or
    # a stream the server cut off without the site hearing of it), never waited on for ever.
    transport.upload_stall_s = exp.server.stream_stall_s
    structlog.contextvars.bind_contextvars(experiment=exp.name)
    log.info(
        "site.starting",
        server=args.server,
        backend=exp.backend.name,
        partition=served.sha256 if served is not None else None,
    )
    data = site_data(args, served)
    ranks = start_ranks(args, exp, data, state_dir)
    try:
        return _serve_site(args, exp, transport, data, state_dir, metrics, readiness, ranks)
    except Exception:
        # A collective fails on rank 0 as soon as a lost rank's sockets close; the
        # watchdog names the rank (client/ranks.py).
        if ranks is not None and ranks.wait_lost(timeout=10.0):
            raise RankLost(ranks.lost) from None
        raise
    finally:
        transport.close()
        if ranks is not None:
            ranks.close()


def _serve_site(
    args: argparse.Namespace,
    exp: ExperimentConfig,
    transport: GrpcTransport,
    data,  # type: ignore[no-untyped-def]
    state_dir: Path,
    metrics: ClientMetrics,
    readiness: SiteReadiness,
    ranks,  # type: ignore[no-untyped-def]
) -> int:
    from dvla.client.backends import build_backend
    from dvla.client.site import SiteDaemon

    backend = build_backend(exp, site_id=args.site_id, data=data, state_dir=state_dir)
    backend.load_personal(state_dir / "personal")
    daemon = SiteDaemon(
        transport,
        exp,
        args.site_id,
        backend,
        state_dir,
        metrics,
        retry_budget_s=args.retry_budget_s,
    )
    readiness.daemon = daemon
    if ranks is not None:
        ranks.on_lost(daemon.stop)  # the site stops, and exits 1 below (restarted)

    def on_signal(signum: int, _frame: object) -> None:
        log.info("site.signal", signal=signal.Signals(signum).name)
        readiness.stopping = True  # before the stop: probes see it while the site winds down
        daemon.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        daemon.run()
    except InterruptedError:
        if ranks is not None and ranks.lost is not None:
            raise RankLost(ranks.lost) from None
        raise
    return exitcodes.OK


def main(argv: list[str] | None = None) -> int:
    from dvla.client.site import ServerUnreachable, SiteRefused
    from dvla.client.transfer import TransferError
    from dvla.client.transport import TransportError

    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    tune_malloc()
    try:
        return run(args)
    except (ConfigError, TlsError) as err:
        print(f"dvla-client: {err}", file=sys.stderr)
        return exitcodes.USAGE
    except SiteRefused as err:
        print(f"dvla-client: refused by the server: {err}", file=sys.stderr)
        return exitcodes.REFUSED
    except ServerUnreachable as err:
        print(f"dvla-client: {err}", file=sys.stderr)
        return exitcodes.UNREACHABLE
    except RankLost as err:
        # Restarted (systemd's Restart=on-failure): the site resumes from its state.
        print(f"dvla-client: {err}; the site stops and resumes when restarted", file=sys.stderr)
        return exitcodes.FAILURE
    except InterruptedError:
        print("dvla-client: interrupted", file=sys.stderr)
        return exitcodes.INTERRUPTED
    except TransferError as err:
        # What the server sent breaks the experiment's stream contract (a broadcast of
        # another codec or dtype, a record no decoder takes): retrying gets the same bytes.
        print(f"dvla-client: the server's broadcast is unusable: {err}", file=sys.stderr)
        return exitcodes.REFUSED
    except TransportError as err:
        refused = err.refusal or err.code == "UNAUTHENTICATED"
        what = "refused by the server" if refused else f"server error {err.code}"
        print(f"dvla-client: {what}: {err.details}", file=sys.stderr)
        return exitcodes.REFUSED if refused else exitcodes.FAILURE
    except Exception as err:
        # The site's state directory (spool, downloads, progress, personal parameters,
        # the metrics file) is full: 6, as for the server's; anything else is unexpected.
        full = disk_full(err)
        if full is None:
            raise
        print(f"dvla-client: {disk_full_message(full, args.state_dir)}", file=sys.stderr)
        return exitcodes.CHECKPOINT_FAILED


if __name__ == "__main__":
    sys.exit(main())
