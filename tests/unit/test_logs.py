"""configure_logging: the libraries' logging, warnings and prints become structlog events.

Each case runs in a fresh interpreter: the set-up is process-wide (root handler,
``warnings.showwarning``, structlog's global configuration), as in a daemon's main.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

EMIT = """
import logging, sys, warnings
from pathlib import Path
import structlog
from dvla.common.logs import configure_logging, prints_to_log

log_file = Path(sys.argv[1]) if len(sys.argv) > 1 else None
configure_logging("info", json_logs=True, log_file=log_file)
lib = logging.getLogger("somelib")
lib.warning("library warning")
lib.info("library info")
lib.debug("library debug")
logging.debug("root debug")  # would install basicConfig's plain-text handler unconfigured
warnings.warn("deprecated thing", FutureWarning)
with prints_to_log("somelib"):
    print("a library print")
structlog.get_logger().warning("dvla.own_warning", k=1)
structlog.get_logger().info("dvla.own_info")
lib.error("library error")
print("handlers", len(logging.getLogger().handlers))
"""


def _run(*args: str) -> subprocess.CompletedProcess:
    r = subprocess.run(
        [sys.executable, "-c", EMIT, *args], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    return r


def _events(text: str) -> dict[str, dict]:
    return {e["event"]: e for e in map(json.loads, text.splitlines())}


def test_a_daemon_logs_the_libraries_as_json_events() -> None:
    r = _run()
    assert r.stdout == "handlers 1\n"  # the print went to the log; no basicConfig handler
    events = _events(r.stderr)  # every line is a JSON event
    assert events["library warning"]["logger"] == "somelib"
    assert events["library warning"]["level"] == "warning"
    assert events["library error"]["level"] == "error"
    assert events["deprecated thing"]["category"] == "FutureWarning"
    assert events["deprecated thing"]["logger"] == "py.warnings"
    assert (events["a library print"]["level"], events["a library print"]["logger"]) == (
        "info",
        "somelib",
    )
    assert events["dvla.own_warning"]["k"] == 1
    assert "library debug" not in events and "root debug" not in events  # below info


def test_the_tool_keeps_library_output_in_its_file(tmp_path: Path) -> None:
    log = tmp_path / "logs" / "decent-vla.log"
    r = _run(str(log))
    # The terminal: dvla's own warnings and any error; the libraries' warnings, prints
    # and dvla's info events only in the file.
    assert r.stderr.splitlines() == ["warning: dvla.own_warning k=1", "error: library error"]
    events = _events(log.read_text())
    assert {"library warning", "deprecated thing", "a library print", "dvla.own_info"} <= set(
        events
    )
