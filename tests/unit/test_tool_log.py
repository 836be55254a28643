"""`decent-vla payload`, `run --dry-run`, `pin`, `partition`, `fetch`: the libraries'
warnings (peft's FutureWarning, the hub client's retries) go to the tool's log file, not
the terminal, as they do in `make demo`. A fresh interpreter: the set-up is process-wide.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

EMIT = """
import logging, sys, warnings
import structlog
from dvla.experiment import cli

cli._configure_tool_logging(sys.argv[1])
warnings.warn("Support for Transformers < 5.6 is deprecated in PEFT", FutureWarning)
logging.getLogger("huggingface_hub.utils._http").warning("Retrying in 1s [Retry 1/5].")
structlog.get_logger("dvla.fetch").warning("fetch.own_warning", k=1)
"""


def test_library_warnings_go_to_the_log_file(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-c", EMIT, "payload"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines() == ["warning: fetch.own_warning k=1"]  # dvla's own only
    events = [json.loads(line) for line in (tmp_path / ".dvla/logs/decent-vla.log").open()]
    assert [e["event"] for e in events] == [
        "Support for Transformers < 5.6 is deprecated in PEFT",
        "Retrying in 1s [Retry 1/5].",
        "fetch.own_warning",
    ]
    assert events[0]["category"] == "FutureWarning"
