"""decent-vla: run, plan and report experiments; build offline assets.

decent-vla run EXPERIMENT.yaml [--out runs/NAME] [--resume] [--dry-run]
decent-vla demo                 a real federation on loopback (tiny SmolVLA)
decent-vla payload EXPERIMENT.yaml
decent-vla pin EXPERIMENT.yaml  write the federated scope into the file (scope_pin)
decent-vla partition EXPERIMENT.yaml OUT.json   the split, for dvla-server --partition
decent-vla fetch EXPERIMENT.yaml [--dry-run]   checkpoints, tokenizers, datasets into the cache
decent-vla report RUN [RUN ...] [--out DIR] [--paper-table I|II|III|IV|V]
decent-vla heterogeneity RUN [--out DIR] [--top N]   cross-site W1 from the sites' sketches
decent-vla make-dataset OUT [--shape libero|so101]   synthetic LIBERO-like / SO-101 sites
decent-vla trial RUN --site S --task T --result pass|fail [--stage S] | --import FILE.jsonl
decent-vla make-tiny POLICY OUT --dataset DIR   a tiny real lerobot policy
decent-vla eval PRETRAINED|RUN [--round N] [--site site-K] [--tasks ...]   LIBERO
decent-vla setup [--policy DIR ...]   LIBERO offline for any process (make install runs it)
decent-vla plugins              the strategies, policies, codecs and runtimes installed
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from dvla.common import __version__, exitcodes
from dvla.common.config import ConfigError, load_config
from dvla.common.logs import configure_logging
from dvla.experiment.evalcommand import add_eval_parser, eval_command
from dvla.experiment.make_dataset import add_make_dataset_parser, make_dataset_command
from dvla.experiment.trialcommand import add_trial_parser, trial_command

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPO_ROOT / "configs" / "demo.yaml"
DEMO_ASSETS = Path(".dvla") / "assets"
# Where the library warnings and logs of the commands that load an experiment go (peft's
# FutureWarning, the hub's retries) before a run directory exists: the terminal shows
# dvla's own lines and one line per error.
TOOL_LOG = Path(".dvla") / "logs" / "decent-vla.log"
_TOOL_LOG_COMMANDS = ("run", "payload", "pin", "partition", "fetch", "make-tiny", "make-dataset")


def _tiny_choices() -> list[str] | None:
    """make-tiny's choices: the installed lerobot policies with a tiny builder (None when
    a plugin does not load: make-tiny then names it)."""
    from dvla.common.plugins import PluginError
    from dvla.tiny import tiny_policy_names

    try:
        return list(tiny_policy_names())
    except PluginError:
        return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="decent-vla", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=f"decent-vla {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("run", help="run an experiment: server + sites on this machine")
    r.add_argument("config", help="experiment YAML file")
    r.add_argument("--out", help="run directory (default runs/NAME)")
    r.add_argument("--resume", action="store_true", help="carry on an interrupted run")
    r.add_argument("--dry-run", action="store_true", help="print the plan and stop")
    r.add_argument(
        "--listen",
        default="127.0.0.1:0",
        help="server address (execution grpc: where remote sites connect)",
    )
    r.add_argument(
        "--tls-dir",
        help="execution grpc: the server's mutual-TLS files (deploy/make-certs.sh OUT/server)",
    )
    d = sub.add_parser("demo", help="build tiny offline assets and run configs/demo.yaml")
    d.add_argument("--out", default="runs/demo", help="run directory (replaced)")
    pn = sub.add_parser(
        "pin", help="write the federated scope (scope_pin) into the experiment file"
    )
    pn.add_argument("config", help="experiment YAML file (rewritten in place)")
    pn.add_argument("--data", help="dataset to build the policy with (default data.repo_id)")
    pt = sub.add_parser(
        "partition", help="write the experiment's partition manifest (dvla-server --partition)"
    )
    pt.add_argument("config", help="experiment YAML file")
    pt.add_argument("out", help="manifest JSON file to write")
    pl = sub.add_parser("payload", help="parameters and bytes per round, full-size model")
    pl.add_argument("config", help="experiment YAML file")
    fe = sub.add_parser(
        "fetch", help="download what the experiment loads from the hub (for offline nodes)"
    )
    fe.add_argument("config", help="experiment YAML file")
    fe.add_argument("--dry-run", action="store_true", help="list what it needs and stop")
    rp = sub.add_parser("report", help="tables and plots of one or more runs")
    rp.add_argument("runs", nargs="+", help="run directories")
    rp.add_argument("--out", help="where to write the report (default RUN/report)")
    rp.add_argument(
        "--paper-table",
        choices=["I", "II", "III", "IV", "V"],
        help="print that table of the paper (Sec. V) from the runs instead",
    )
    he = sub.add_parser(
        "heterogeneity", help="per-joint W1 between sites, from their feature statistics only"
    )
    he.add_argument("run", help="run directory (or a server state directory)")
    he.add_argument("--out", help="where to write the report (default RUN/report)")
    he.add_argument("--top", type=int, default=10, help="rows of the most divergent table")
    add_make_dataset_parser(sub)
    add_trial_parser(sub)
    mt = sub.add_parser("make-tiny", help="build a tiny real lerobot policy, offline")
    mt.add_argument("policy", choices=_tiny_choices())
    mt.add_argument("out", help="output pretrained directory")
    mt.add_argument("--dataset", required=True, help="dataset whose features/stats to use")
    add_eval_parser(sub)
    sub.add_parser("plugins", help="list the installed plugins: kind, name, distribution")
    st = sub.add_parser(
        "setup", help="make LIBERO usable offline by any process (lerobot-eval included)"
    )
    st.add_argument(
        "--policy",
        action="append",
        default=[],
        help="an export moved to this machine: register its vlm/ in the hub cache (repeatable)",
    )
    return p


def _plugins() -> int:
    """``decent-vla plugins``: every installed plugin, one row each."""
    from dvla.common.plugins import PluginError, registry

    try:
        reg = registry()
    except PluginError as err:
        print(f"decent-vla plugins: {err}", file=sys.stderr)
        return exitcodes.FAILURE
    rows = [("kind", "name", "distribution", "version")]
    rows += [(p.kind, p.name, p.distribution, p.version) for p in reg]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return exitcodes.OK


def _setup(policies: list[str]) -> int:
    """LIBERO's config.yaml and assets where LIBERO looks; exports' VLMs in the hub cache."""
    from dvla.client.vlm_bundle import register_bundled
    from dvla.eval.libero_setup import LiberoUnavailable, libero_available, setup_libero

    for policy in policies:
        repo_id = register_bundled(policy)
        print(f"{policy}: " + (f"vlm/ registered as {repo_id}" if repo_id else "no vlm/ bundle"))
    why = libero_available()
    if why is not None:
        print(f"LIBERO: not set up ({why})")
        return exitcodes.OK  # LIBERO is optional: training and the demo run without it
    try:
        done = setup_libero()
    except LiberoUnavailable as err:
        print(f"decent-vla setup: {err}", file=sys.stderr)
        return exitcodes.FAILURE
    print(
        f"LIBERO: assets {done['assets']} ({done['assets_state']}); "
        f"config {done['config']} ({done['config_state']})"
    )
    return exitcodes.OK


def ensure_demo_assets(root: Path = DEMO_ASSETS) -> None:
    """The demo's tiny SmolVLA and synthetic dataset, built once (offline, seconds)."""
    from dvla.client.dataset import make_synthetic_libero
    from dvla.experiment.progress import StepLine
    from dvla.tiny import build_tiny_policy

    data = root / "libero-synth"
    if not (data / "meta" / "info.json").exists():
        shutil.rmtree(data, ignore_errors=True)
        with StepLine(f"building the synthetic LIBERO-like dataset in {data}", "episodes") as s:
            make_synthetic_libero(
                data, num_tasks=4, episodes_per_task=4, frames_per_episode=24, on_episode=s.update
            )
    policy = root / "tiny-smolvla"
    if not (policy / "config.json").exists():
        shutil.rmtree(policy, ignore_errors=True)
        with StepLine(f"building a tiny SmolVLA in {policy}"):
            build_tiny_policy("smolvla", policy, data)


def _demo(out: str) -> int:
    from dvla.experiment.launcher import run_command, tool_log

    shutil.rmtree(out, ignore_errors=True)
    # The tool's own log (the assets' build included) goes where the run's logs go.
    configure_logging("info", log_file=tool_log(Path(out)))
    ensure_demo_assets()
    return run_command(str(DEMO_CONFIG), out, False, False, "127.0.0.1:0")


def _payload(config: str) -> int:
    from dvla.common.logs import prints_to_log
    from dvla.experiment.payload import format_payload, payload_report
    from dvla.experiment.plan import direction_lines

    exp = load_config(config)
    with prints_to_log("lerobot"):  # "Reducing the number of VLM layers": the log file's
        report = payload_report(exp)
    # Under the table (the paper's bf16 measure), each direction under the experiment's
    # codecs, in the lines the plan (--dry-run) prints.
    wire = [
        f"each direction under the experiment's codecs ({report['scope_params']:,} parameters):",
        *direction_lines(report["directions"]),
        report["compression_note"],
    ]
    table = format_payload(report).rstrip("\n")  # "" for the numpy test backend
    print("\n\n".join(x for x in (table, "\n".join(wire)) if x))
    return exitcodes.OK


def _partition(config: str, out: str) -> int:
    """The manifest an operator hands dvla-server (decent-vla run writes its own)."""
    from dvla.common.atomic import write_bytes_atomic
    from dvla.experiment.plan import make_partition

    part = make_partition(load_config(config))
    if part is None:
        raise ConfigError(
            f"{config} splits no dataset (no data.repo_id, or scheme site_owned): "
            "dvla-server needs no --partition"
        )
    write_bytes_atomic(Path(out), part.to_json().encode())
    print(f"{out}: {part.scheme}, {part.num_clients} sites, sha256 {part.sha256}")
    return exitcodes.OK


def _pin(config: str, data: str | None) -> int:
    from dvla.common.config import NumpyBackendConfig
    from dvla.experiment.pin import compute_pin, write_pin

    exp = load_config(config)
    if isinstance(exp.backend, NumpyBackendConfig):
        print(f"{config}: the numpy backend's scope follows from the file; nothing to pin")
        return exitcodes.OK
    pin = compute_pin(exp, data)
    write_pin(Path(config), pin)
    print(
        f"{config}: scope_pin written ({pin.num_tensors} tensors, {pin.num_params} parameters, "
        f"manifest {pin.manifest_sha256[:16]}...)"
    )
    return exitcodes.OK


def _configure_tool_logging(command: str) -> None:
    if command in _TOOL_LOG_COMMANDS:
        try:
            configure_logging("info", log_file=TOOL_LOG)
        except OSError:  # a read-only working directory: the terminal, as before
            configure_logging("warning")
            return
        import logging

        import huggingface_hub.utils.logging  # noqa: F401  (adds a stderr handler at import)

        # Its records also reach the root handler (the log file); its own plain-text
        # handler would print "Retrying in 1s [Retry 1/5]" on the terminal besides.
        hub = logging.getLogger("huggingface_hub")
        for h in [h for h in hub.handlers if type(h) is logging.StreamHandler]:
            hub.removeHandler(h)
        return
    configure_logging("warning")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _configure_tool_logging(args.command)
    try:
        if args.command == "run":
            from dvla.experiment.launcher import run_command

            if not args.dry_run:
                from dvla.experiment.fetch import preflight

                preflight(load_config(args.config))  # one line, before the daemons start

            return run_command(
                args.config, args.out, args.resume, args.dry_run, args.listen, args.tls_dir
            )
        if args.command == "demo":
            return _demo(args.out)
        if args.command == "plugins":
            return _plugins()
        if args.command == "payload":
            return _payload(args.config)
        if args.command == "fetch":
            from dvla.experiment.fetch import fetch_command

            return fetch_command(args.config, args.dry_run)
        if args.command == "pin":
            return _pin(args.config, args.data)
        if args.command == "partition":
            return _partition(args.config, args.out)
        if args.command == "report":
            if args.paper_table is not None:
                from dvla.experiment.paper_tables import paper_table_command

                return paper_table_command(args.paper_table, args.runs)
            from dvla.experiment.report import report_command

            return report_command(args.runs, args.out)
        if args.command == "heterogeneity":
            from dvla.experiment.heterogeneity import heterogeneity_command

            return heterogeneity_command(args.run, args.out, args.top)
        if args.command == "make-dataset":
            return make_dataset_command(args)
        if args.command == "trial":
            return trial_command(args)
        if args.command == "make-tiny":
            from dvla.tiny import build_tiny_policy

            print(build_tiny_policy(args.policy, Path(args.out), Path(args.dataset)))
            return exitcodes.OK
        if args.command == "eval":
            return eval_command(args)
        if args.command == "setup":
            return _setup(args.policy)
    except ConfigError as err:
        print(f"decent-vla {args.command}: {err}", file=sys.stderr)
        return exitcodes.USAGE
    except (ValueError, FileExistsError, FileNotFoundError) as err:
        print(f"decent-vla {args.command}: {err}", file=sys.stderr)
        return exitcodes.USAGE
    return exitcodes.USAGE


if __name__ == "__main__":
    sys.exit(main())
