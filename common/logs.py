"""structlog set-up, done once in each daemon's main: JSON off a terminal, pretty on one.

Libraries log through the standard ``logging`` module, ``warnings`` and their own progress
bars (lerobot's torchcodec fallback, peft's FutureWarning, HF datasets' ``Map:`` bars).
``configure_logging`` routes the first two through the same structlog pipeline as dvla's
own events (one JSON line each, with the library's logger name and level), so a daemon's
log file stays machine-readable and a terminal shows no library tracebacks; it turns the
progress bars off. With ``log_file`` (the ``decent-vla`` tool during a run) events go to
that file and only dvla's own warnings and errors also reach the terminal.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import sys
import warnings
from collections.abc import Iterator, Mapping, MutableMapping
from pathlib import Path
from typing import IO, Any, TextIO

import structlog

_LEVELS = logging.getLevelNamesMapping()


class _ToStructlog(logging.Handler):
    """Standard-library records as structlog events (one writer, one format, one level)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            log = structlog.get_logger()
            fields: dict[str, Any] = {"logger": record.name}
            if record.exc_info and record.exc_info[0] is not None:
                fields["exc_info"] = record.exc_info
            log.log(record.levelno, record.getMessage(), **fields)
        except Exception:  # a log call must never take the process down
            self.handleError(record)


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: IO[str] | None = None,
    line: str | None = None,
) -> None:
    # What logging.captureWarnings would do, with the fields kept apart instead of
    # one pre-formatted text holding the source line.
    structlog.get_logger().warning(
        str(message), logger="py.warnings", category=category.__name__, where=f"{filename}:{lineno}"
    )


class _Stderr:
    """``sys.stderr`` as it is at each write, not as it was when logging was configured:
    whoever swaps it later (a test's capture, a tool redirecting its console) gets the
    events, and nothing writes to a stream already closed."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()


STDERR: Any = _Stderr()


def _console_tee(stream: IO[str], min_level: int) -> structlog.typing.Processor:
    """A processor that also prints dvla's own events at ``min_level`` and above, and
    any library's errors (a library's warnings are for the log file)."""

    def tee(_logger: Any, _name: str, event: MutableMapping[str, Any]) -> Mapping[str, Any]:
        level = _LEVELS.get(str(event.get("level", "info")).upper(), logging.INFO)
        source = str(event.get("logger", "dvla"))
        if level >= min_level and (source.startswith("dvla") or level >= logging.ERROR):
            skip = {"event", "level", "timestamp", "logger"}
            extra = " ".join(f"{k}={v}" for k, v in event.items() if k not in skip)
            stream.write(f"{event.get('level', 'info')}: {event.get('event')} {extra}".rstrip())
            stream.write("\n")
            stream.flush()
        return event

    return tee


def quiet_library_progress() -> None:
    """No HF datasets progress bars: one per saved episode (``Map: 100%``) says nothing.

    The environment variable, not ``datasets.disable_progress_bars()``: lerobot wraps its
    own reads in ``SuppressProgressBars``, whose exit turns the bars back on, while the
    variable has priority (and is inherited by the daemons a launcher starts). That exit
    then warns that it cannot enable them, which is the point; that warning is dropped.
    An explicit ``HF_DATASETS_DISABLE_PROGRESS_BARS=0`` keeps the bars.
    """
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    warnings.filterwarnings(
        "ignore", message="Cannot enable progress bars: environment variable", category=UserWarning
    )
    if "datasets" in sys.modules and os.environ["HF_DATASETS_DISABLE_PROGRESS_BARS"] == "1":
        sys.modules["datasets"].disable_progress_bars()  # imported before the variable was set


def configure_logging(
    level: str = "info",
    json_logs: bool | None = None,
    *,
    log_file: Path | None = None,
    console_level: str = "warning",
) -> None:
    """structlog for dvla's events, with stdlib logging and warnings routed into it."""
    stream: TextIO = STDERR
    if log_file is not None:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        stream = open(log_file, "a", buffering=1)  # noqa: SIM115 (lives as long as the process)
        json_logs = True
    if json_logs is None:
        json_logs = not stream.isatty()
    renderer: structlog.typing.Processor = (
        structlog.processors.JSONRenderer()
        if json_logs
        else structlog.dev.ConsoleRenderer(colors=stream.isatty())
    )
    tee = [_console_tee(STDERR, _LEVELS[console_level.upper()])] if log_file else []
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            *tee,
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level.upper()]),
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        # The decent-vla tool reconfigures once its run directory is known; a daemon
        # configures once and keeps its loggers.
        cache_logger_on_first_use=log_file is None,
    )
    # A root handler also stops libraries' logging.debug() calls from installing
    # basicConfig's plain-text stderr handler (lerobot does so at import).
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, _ToStructlog)]:
        root.removeHandler(h)
    root.addHandler(_ToStructlog())
    root.setLevel(_LEVELS[level.upper()])
    warnings.showwarning = _show_warning
    quiet_library_progress()


class _LineLog(io.TextIOBase):
    """A text stream whose lines become structlog events (for libraries that print).

    Unconfigured structlog prints to ``sys.stdout``, which is this stream: what is
    written while a line is being logged goes to the stream this one replaced.
    """

    def __init__(self, source: str, replaced: IO[str]) -> None:
        self.source, self.replaced, self.pending, self.busy = source, replaced, "", False

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        if self.busy:
            return self.replaced.write(text)
        self.busy = True
        try:
            *lines, self.pending = (self.pending + text).split("\n")
            for line in lines:
                if line.strip():
                    structlog.get_logger().info(line.strip(), logger=self.source)
        finally:
            self.busy = False
        return len(text)


@contextlib.contextmanager
def prints_to_log(source: str) -> Iterator[None]:
    """Lines a library ``print``s (lerobot: "Loading weights from local directory") are
    logged at info as from ``source`` instead of reaching the terminal."""
    sink = _LineLog(source, sys.stdout)
    try:
        with contextlib.redirect_stdout(sink):
            yield
    finally:
        sink.write("\n")


def read_json_events(path: Path) -> list[dict[str, Any]]:
    """The JSON log events of a daemon's log file (other lines, e.g. a traceback, skipped)."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            event = json.loads(line)
        except ValueError:
            continue
        if isinstance(event, dict):
            out.append(event)
    return out
