"""Reports of finished (or running) experiments, read from their run directories.

One run: the per-round table and the loss / success-rate curves (the convergence figure of
the paper, Sec. V-B), written to RUN/report/. Several runs: one summary row each, side by
side (the shape of the paper's Table I), each naming its codecs. Both also draw the train
loss against the cumulative bytes on the wire (``loss_vs_bytes.png``), where runs under
different codecs compare at equal traffic.

The run directory layout read here:

- ``RUN/config.yaml``: the resolved experiment config;
- ``RUN/server/rounds.jsonl``: one JSON object per completed round (see ``RoundRecord``);
- ``RUN/summary.json``: optional; kept as a dict on ``RunData.summary``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dvla.common import plugins
from dvla.common.config import (
    ConfigError,
    ExperimentConfig,
    LerobotBackendConfig,
    load_config,
)
from dvla.common.state_layout import StateLayout
from dvla.experiment.codec_bytes import codecs_label
from dvla.experiment.render import _figure, markdown_table

ROUNDS_FILE = StateLayout(Path("server")).rounds_jsonl
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
LOSS_BYTES_PNG = "loss_vs_bytes.png"


class ReportError(ValueError):
    """A run directory that cannot be reported on; the message names the file."""


@dataclass(frozen=True, slots=True)
class RoundRecord:
    round: int
    num_sites: int
    train_loss: float | None
    val_loss: float | None
    success_rate: float | None  # a fraction in [0, 1], only on evaluated rounds
    bytes_up_wire: int  # all sites together
    bytes_down_wire: int
    bytes_up_raw: int
    bytes_down_raw: int
    duration_s: float
    aggregation_s: float
    # What an evaluated round's success covers ("4 ep/task, step cap 5, partial"), from
    # RUN/eval/round-N/results.json; "" when the rate is not from an evaluation.
    success_protocol: str = ""
    # The privacy accountant's epsilon after the round (rounds.jsonl's privacy.epsilon):
    # None without differential privacy.
    epsilon: float | None = None


@dataclass(frozen=True, slots=True)
class RunData:
    name: str  # the run directory's name
    run_dir: Path
    config: ExperimentConfig
    rounds: tuple[RoundRecord, ...]
    summary: dict[str, Any] | None

    @property
    def final_train_loss(self) -> float | None:
        losses = [r.train_loss for r in self.rounds if r.train_loss is not None]
        return losses[-1] if losses else None

    @property
    def best_val_loss(self) -> float | None:
        losses = [r.val_loss for r in self.rounds if r.val_loss is not None]
        return min(losses) if losses else None

    @property
    def best_success(self) -> tuple[float, int] | None:
        """(best success rate, its round); the earliest round wins a tie."""
        scored = [(r.success_rate, -r.round) for r in self.rounds if r.success_rate is not None]
        if not scored:
            return None
        rate, neg_round = max(scored)
        return rate, -neg_round

    @property
    def total_bytes_wire(self) -> int:
        return sum(r.bytes_up_wire + r.bytes_down_wire for r in self.rounds)

    def loss_by_bytes(self) -> tuple[list[int], list[float]]:
        """(bytes on the wire up to and including each round, both directions and all
        sites; that round's train loss), for the rounds that report a loss."""
        total, xs, ys = 0, [], []
        for r in self.rounds:
            total += r.bytes_up_wire + r.bytes_down_wire
            if r.train_loss is not None:
                xs.append(total)
                ys.append(r.train_loss)
        return xs, ys


@dataclass(frozen=True, slots=True)
class Report:
    runs: tuple[RunData, ...]
    text: str  # the table printed: per round for one run, the summary for several
    files: tuple[Path, ...]  # what was written


# ---------------------------------------------------------------------------- reading
# key -> (type, required, nullable): the contract of the server's rounds.jsonl lines.
_ROUND_FIELDS: dict[str, tuple[type, bool, bool]] = {
    "round": (int, True, False),
    "num_sites": (int, True, False),
    "train_loss": (float, True, True),
    "val_loss": (float, False, True),
    "success_rate": (float, False, True),
    "bytes_up_wire": (int, True, False),
    "bytes_down_wire": (int, True, False),
    "bytes_up_raw": (int, False, False),
    "bytes_down_raw": (int, False, False),
    "duration_s": (float, True, False),
    "aggregation_s": (float, False, False),
}


def _field(obj: dict[str, Any], key: str, where: str) -> Any:
    kind, required, nullable = _ROUND_FIELDS[key]
    if key not in obj:
        if required:
            raise ReportError(f"{where}: missing key {key!r}")
        return None if nullable else kind(0)
    value = obj[key]
    if value is None and nullable:
        return None
    # bool is an int to Python; a flag where a count belongs is a writer bug, not a count.
    ok = isinstance(value, int) if kind is int else isinstance(value, int | float)
    if not ok or isinstance(value, bool) or (kind is float and not math.isfinite(value)):
        want = "an integer" if kind is int else "a finite number"
        raise ReportError(
            f"{where}: {key} is {value!r}; expected {want}" + (" or null" if nullable else "")
        )
    return kind(value)


def _parse_round(obj: Any, where: str) -> RoundRecord:
    if not isinstance(obj, dict):
        raise ReportError(f"{where}: expected a JSON object per line, got {type(obj).__name__}")
    rec = RoundRecord(
        **{key: _field(obj, key, where) for key in _ROUND_FIELDS}, epsilon=_epsilon(obj, where)
    )
    if rec.success_rate is not None and not 0.0 <= rec.success_rate <= 1.0:
        raise ReportError(
            f"{where}: success_rate is {rec.success_rate}; expected a fraction "
            "in [0, 1], not a percentage"
        )
    return rec


def _epsilon(obj: dict[str, Any], where: str) -> float | None:
    """The round's privacy.epsilon (inf: a noise multiplier of 0), if it has one."""
    privacy = obj.get("privacy")
    if privacy is None:
        return None
    eps = privacy.get("epsilon") if isinstance(privacy, dict) else None
    if not isinstance(eps, int | float) or isinstance(eps, bool) or math.isnan(eps):
        raise ReportError(f"{where}: privacy.epsilon is {eps!r}; expected a number")
    return float(eps)


def read_rounds(path: Path) -> tuple[RoundRecord, ...]:
    """The rounds of a rounds.jsonl, by round number."""
    try:
        text = path.read_text()
    except OSError as err:
        raise ReportError(
            f"cannot read {path}: {err.strerror}; a run directory holds "
            f"{ROUNDS_FILE} with one JSON line per completed round"
        ) from None
    by_round: dict[int, RoundRecord] = {}
    lines = text.splitlines()
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as err:
            if n == len(lines) and not text.endswith("\n"):
                break  # a torn last append from a crash (the server skips it too)
            raise ReportError(
                f"{path}:{n}: not valid JSON ({err.msg}); each line is one round's JSON object"
            ) from None
        rec = _parse_round(obj, f"{path}:{n}")
        # A server that resumed from a checkpoint may log a round again; the last line wins.
        by_round[rec.round] = rec
    return tuple(by_round[r] for r in sorted(by_round))


def read_run(run_dir: Path) -> RunData:
    if not run_dir.is_dir():
        raise ReportError(
            f"{run_dir}: not a run directory (it should hold config.yaml and {ROUNDS_FILE})"
        )
    try:
        config = load_config(run_dir / "config.yaml")
    except ConfigError as err:
        raise ReportError(str(err)) from None
    summary = None
    summary_path = run_dir / "summary.json"
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ReportError(f"{summary_path}: unreadable or not JSON ({err})") from None
        if not isinstance(summary, dict):
            raise ReportError(
                f"{summary_path}: expected a JSON object, got {type(summary).__name__}"
            )
    # An evaluation-only run (eval.only) federated nothing: it has no round log.
    rounds = () if config.eval.only else read_rounds(run_dir / ROUNDS_FILE)
    return RunData(
        name=run_dir.resolve().name,
        run_dir=run_dir,
        config=config,
        rounds=_with_success(rounds, run_dir),
        summary=summary,
    )


def _with_success(rounds: tuple[RoundRecord, ...], run_dir: Path) -> tuple[RoundRecord, ...]:
    """The rounds with the success rate of each evaluated round (RUN/eval/round-N/), beside
    the losses: the server's round log knows nothing of the LIBERO evaluations."""
    from dvla.experiment.evalscores import protocol_by_round, read_scores, successes_by_round

    try:
        evaluated = read_scores(run_dir)
        scores, covers = successes_by_round(evaluated), protocol_by_round(evaluated)
    except (OSError, ValueError, TypeError) as err:
        raise ReportError(f"{run_dir / 'eval'}: unreadable evaluation results ({err})") from None
    return tuple(
        dataclasses.replace(
            r, success_rate=scores[r.round], success_protocol=covers.get(r.round, "")
        )
        if r.round in scores
        else r
        for r in rounds
    )


# ---------------------------------------------------------------------------- tables
def human_bytes(n: int) -> str:
    """Decimal units, as the paper quotes payloads (7.24 GB for 3.62 B bf16 parameters)."""
    if abs(n) < 1000:
        return f"{n} B"
    value = n / 1000
    for unit in ("kB", "MB", "GB"):
        if abs(value) < 1000:
            return f"{value:.2f} {unit}"
        value /= 1000
    return f"{value:.2f} TB"


def _loss(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f}"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.2f}%"


def _round_row(
    r: RoundRecord, has_val: bool, has_success: bool, has_eps: bool = False
) -> list[str]:
    evals = ([_loss(r.val_loss)] if has_val else []) + (
        [_pct(r.success_rate) + (f" ({r.success_protocol})" if r.success_protocol else "")]
        if has_success
        else []
    )
    evals += ["-" if r.epsilon is None else f"{r.epsilon:.4g}"] if has_eps else []
    return [
        str(r.round),
        _loss(r.train_loss),
        *evals,
        str(r.num_sites),
        human_bytes(r.bytes_up_wire),
        human_bytes(r.bytes_down_wire),
        f"{r.duration_s:.1f}",
    ]


def rounds_table(run: RunData) -> str:
    """Per-round table; the val and success columns appear only when some round has them."""
    has_val = any(r.val_loss is not None for r in run.rounds)
    has_success = any(r.success_rate is not None for r in run.rounds)
    evals = (["val_loss"] if has_val else []) + (["success"] if has_success else [])
    has_eps = any(r.epsilon is not None for r in run.rounds)  # differential privacy
    evals += ["epsilon"] if has_eps else []
    headers = ["round", "train_loss", *evals, "sites", "up", "down", "duration_s"]
    rows = [_round_row(r, has_val, has_success, has_eps) for r in run.rounds]
    up = human_bytes(sum(r.bytes_up_wire for r in run.rounds))
    down = human_bytes(sum(r.bytes_down_wire for r in run.rounds))
    wall = sum(r.duration_s for r in run.rounds)
    title = f"# {run.name} ({run.config.name}): {len(run.rounds)}/{run.config.fl.rounds} rounds"
    total = f"total: up {up}, down {down} (wire), {wall:.1f} s"
    codecs = f"codecs: {codecs_label(run.config)}"
    return "\n".join([title, "", markdown_table(headers, rows), "", total, codecs])


def _scope(cfg: ExperimentConfig) -> str:
    b = cfg.backend
    if not isinstance(b, LerobotBackendConfig):
        return "-"
    if b.scope == "lora" and b.lora is not None:
        return f"lora r{b.lora.r}"
    return f"{b.scope}+personal" if b.outside_scope == "personal" else b.scope


def _strategy(cfg: ExperimentConfig) -> str:
    """The strategy plugin's label: its name and the knob the paper varies (FedProx mu,
    FedOpt server lr)."""
    s = cfg.fl.strategy
    label = plugins.strategy(s.name).label
    return s.name if label is None else label(s)


SUMMARY_HEADERS = ["run", "policy", "scope", "strategy", "codec", "clients", "rounds",
                   "final train loss", "best val loss", "best success (round)",
                   "total bytes"]  # fmt: skip


def _summary_row(run: RunData) -> list[str]:
    b, best = run.config.backend, run.best_success
    policy = b.policy if isinstance(b, LerobotBackendConfig) else b.name
    best_text = "-" if best is None else f"{_pct(best[0])} (r{best[1]})"
    return [run.name, policy, _scope(run.config), _strategy(run.config),
            codecs_label(run.config), str(run.config.num_clients),
            f"{len(run.rounds)}/{run.config.fl.rounds}",
            _loss(run.final_train_loss), _loss(run.best_val_loss), best_text,
            human_bytes(run.total_bytes_wire)]  # fmt: skip


def summary_table(runs: list[RunData]) -> str:
    """One row per run, side by side (the shape of the paper's Table I)."""
    return markdown_table(SUMMARY_HEADERS, [_summary_row(run) for run in runs])


# ---------------------------------------------------------------------------- plots
def _round_axis(ax: Any) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.set_xlabel("federated round")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # rounds are whole numbers
    ax.grid(alpha=0.3)


def _series(run: RunData, attr: str, scale: float = 1.0) -> tuple[list[int], list[float]]:
    pts = [(r.round, getattr(r, attr)) for r in run.rounds if getattr(r, attr) is not None]
    return [p[0] for p in pts], [scale * p[1] for p in pts]


def plot_run(run: RunData, path: Path) -> None:
    fig = _figure(7.0, 4.0)
    ax = fig.add_subplot()
    ax.plot(*_series(run, "train_loss"), label="train loss", color="#1F6FA8")
    if run.best_val_loss is not None:
        ax.plot(*_series(run, "val_loss"), label="val loss", color="#1F6FA8", ls="--")
    ax.set(ylabel="loss", title=run.name)
    _round_axis(ax)
    handles, labels = ax.get_legend_handles_labels()
    if run.best_success is not None:
        ax2 = ax.twinx()
        ax2.plot(
            *_series(run, "success_rate", 100.0), marker="o", color="#B4653A", label="success rate"
        )
        ax2.set(ylabel="success (%)", ylim=(0, 100))
        more = ax2.get_legend_handles_labels()
        handles, labels = handles + more[0], labels + more[1]
    ax.legend(handles, labels, loc="best")
    fig.savefig(path, dpi=120)


def plot_runs(runs: list[RunData], path: Path) -> None:
    scored = any(run.best_success is not None for run in runs)
    fig = _figure(11.0 if scored else 7.0, 4.0)
    axes = fig.subplots(1, 2 if scored else 1, squeeze=False)[0]
    for run in runs:
        axes[0].plot(*_series(run, "train_loss"), label=run.name)
        if scored:
            axes[1].plot(*_series(run, "success_rate", 100.0), marker="o", label=run.name)
    axes[0].set(ylabel="train loss")
    if scored:
        axes[1].set(ylabel="success (%)", ylim=(0, 100))
    for ax in axes:
        _round_axis(ax)
        ax.legend(loc="best", fontsize="small")
    fig.savefig(path, dpi=120)


def plot_loss_bytes(runs: list[RunData], path: Path) -> None:
    """Train loss against cumulative wire bytes, one line per run, labelled with its
    codecs: what a lossy codec saves shows as a curve shifted left."""
    from matplotlib.ticker import EngFormatter

    fig = _figure(7.0, 4.0)
    ax = fig.add_subplot()
    for run in runs:
        ax.plot(*run.loss_by_bytes(), marker=".", label=f"{run.name} ({codecs_label(run.config)})")
    ax.set(
        xlabel="bytes on the wire, cumulative (up + down, all sites)",
        ylabel="train loss",
        title=runs[0].name if len(runs) == 1 else None,
    )
    ax.xaxis.set_major_formatter(EngFormatter(unit="B"))  # decimal prefixes, as the tables
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.savefig(path, dpi=120)


# ---------------------------------------------------------------------------- entry
def build_report(run_dirs: list[Path], out: Path | None = None) -> Report:
    """One run: rounds.md, curves.png and loss_vs_bytes.png in out (default RUN/report).
    Several runs: the summary table, and summary.md plus both plots in out when out is
    given."""
    if not run_dirs:
        raise ReportError(
            "no run directories given; pass one (per-round report) or more (summary side by side)"
        )
    runs = [read_run(Path(d)) for d in run_dirs]
    files: list[Path] = []
    if len(runs) == 1:
        run = runs[0]
        text = rounds_table(run)
        target = out if out is not None else run.run_dir / "report"
        target.mkdir(parents=True, exist_ok=True)
        (target / "rounds.md").write_text(text + "\n")
        files.append(target / "rounds.md")
        if run.rounds:  # nothing to draw before the first round completes
            plot_run(run, target / "curves.png")
            plot_loss_bytes(runs, target / LOSS_BYTES_PNG)
            files += [target / "curves.png", target / LOSS_BYTES_PNG]
        return Report(runs=tuple(runs), text=text, files=tuple(files))
    text = summary_table(runs)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.md").write_text(text + "\n")
        plot_runs(runs, out / "curves.png")
        plot_loss_bytes(runs, out / LOSS_BYTES_PNG)
        files += [out / "summary.md", out / "curves.png", out / LOSS_BYTES_PNG]
    return Report(runs=tuple(runs), text=text, files=tuple(files))


def report_command(run_dirs: list[str], out: str | None) -> int:
    """``decent-vla report RUN [RUN ...] [--out DIR]``: print the table; 0 on success.
    (``--paper-table`` is ``paper_tables.paper_table_command``, which imports this.)"""
    from dvla.eval.trials import TrialError
    from dvla.experiment.trial_report import runs_trial_report

    try:
        report = build_report([Path(d) for d in run_dirs], Path(out) if out else None)
        # Runs with recorded trials (decent-vla trial) also get the real-robot bars and
        # stage-wise rates: in --out, else beside the first run's report.
        target = Path(out) if out else report.runs[0].run_dir / "report"
        trials = runs_trial_report(report.runs, target)
    except (ReportError, TrialError, OSError) as err:
        print(f"decent-vla report: {err}", file=sys.stderr)
        return 2
    print(report.text)
    files = list(report.files)
    if trials is not None:
        print("\n" + trials.text)
        files += trials.files
    for f in files:
        print(f"wrote {f}", file=sys.stderr)
    return 0
