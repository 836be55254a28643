"""The exit code of ``decent-vla run``, from its children's, and the one line that says why.

Each daemon ends with a code of common/exitcodes.py and, when it fails, one line
``dvla-server: ...`` / ``dvla-client: ...`` in its log. The run's code follows the child
that ended it (docs/explanation/fault-model.md, "Exit codes"):

- the server (or a runtime's launch process) completed: 0, whatever a site did;
- every site failed (the launcher then stops the server): the first site to fail;
- else the server's;
- a child's 2, 3, 4, 5 and 6 pass through; any other code, and a death by a signal
  (a negative return code, which ``sys.exit`` would turn into 256 - N, e.g. 241 for a
  SIGTERM), is 1: unexpected.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from dvla.common import exitcodes
from dvla.common.supervisor import Child

# The codes a child's exit passes on to the run unchanged.
PASSED_ON = (
    exitcodes.OK,
    exitcodes.USAGE,
    exitcodes.INTERRUPTED,
    exitcodes.REFUSED,
    exitcodes.UNREACHABLE,
    exitcodes.CHECKPOINT_FAILED,
)
# The daemons' own one-line errors start with their name (client/main.py, server/main.py);
# a runtime's launch process (runtimes/flower/launch.py) starts its with the runtime's
# name, which is its child's name here: ``flower: the federation cannot go on: ...``.
_PREFIXES = ("dvla-client: ", "dvla-server: ")
# Where that line is: the last thing a failing daemon writes, but for a few log events.
_SEARCHED_LINES = 40
_MAX_LINE = 400


class RunFailed(RuntimeError):
    """A run that ended with a child's failure: ``code`` is the run's exit code."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def child_code(returncode: int) -> int:
    """The run's exit code for a child that ended with ``returncode``."""
    return returncode if returncode in PASSED_ON else exitcodes.FAILURE


def error_line(log_text: str, name: str = "") -> str:
    """A child's own error, one line: its last ``dvla-...: `` (or ``NAME: ``) line near
    the end of its log, else its last line (a traceback's last line names the exception)."""
    lines = [x.strip() for x in log_text.splitlines()[-_SEARCHED_LINES:] if x.strip()]
    prefixes = (*_PREFIXES, f"{name}: ") if name else _PREFIXES
    own = [x for x in lines if x.startswith(prefixes)]
    line = (own or lines or ["(its log is empty)"])[-1]
    return line if len(line) <= _MAX_LINE else line[: _MAX_LINE - 3] + "..."


@dataclass(frozen=True)
class Ended:
    """A child that has exited: its name, return code and own one-line error."""

    name: str
    returncode: int
    line: str

    @classmethod
    def of(cls, name: str, returncode: int, log_path: Path) -> Ended:
        try:
            text = log_path.read_text(errors="replace")
        except OSError:
            text = ""
        return cls(name, returncode, error_line(text, name))

    def describe(self) -> str:
        how = (
            f"was killed by signal {-self.returncode}"
            if self.returncode < 0
            else f"exited with code {self.returncode}"
        )
        return f"{self.name} {how}: {self.line}"


class SiteFailures:
    """The sites that failed, in the order they did; each is due to be noted once
    ``hold_s`` has passed since it failed."""

    def __init__(self, hold_s: float) -> None:
        self.hold_s = hold_s
        self.ended: list[Ended] = []
        self._at: dict[str, float] = {}
        self._noted: set[str] = set()

    def poll(self, sites: Iterable[Child], now: float) -> None:
        """Record the sites that have exited with an error since the last poll."""
        for s in sites:
            rc = s.returncode
            if rc not in (None, 0) and s.name not in self._at:
                self.ended.append(Ended.of(s.name, rc, s.log_path))
                self._at[s.name] = now

    def due(self, now: float) -> list[Ended]:
        """The failures to note now (each once)."""
        out = [
            e
            for e in self.ended
            if e.name not in self._noted and now - self._at[e.name] >= self.hold_s
        ]
        self._noted.update(e.name for e in out)
        return out


def first_failed(children: Iterable[Child]) -> Ended | None:
    """The first of ``children`` (start order) that has exited with an error."""
    for c in children:
        rc = c.returncode
        if rc not in (None, 0):
            return Ended.of(c.name, rc, c.log_path)
    return None


def run_exit(
    server: Ended, failed_sites: Sequence[Ended], every_site_failed: bool
) -> tuple[int, str]:
    """The run's exit code and its one line ("" when it completed), by the rule above;
    ``failed_sites`` in the order they failed."""
    if server.returncode == exitcodes.OK:
        return exitcodes.OK, ""
    if every_site_failed and failed_sites:
        first = failed_sites[0]
        return child_code(first.returncode), f"every site failed; {first.describe()}"
    return child_code(server.returncode), server.describe()
