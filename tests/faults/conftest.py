"""The fault suite's report: every test adds a row, the table prints at the end of the
session (terminal summary, so `make test` shows it too) and is written to a file
($DVLA_FAULT_REPORT, default build/fault-report.md)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.faults import harness

ROOT = Path(__file__).resolve().parents[2]
_REPORT = pytest.StashKey["FaultReport"]()


@dataclass
class Row:
    fault: str
    injected: int = 0
    survived: bool = False  # set last, once every assertion of the test has passed
    rounds_lost: int | None = None
    bytes_resent: str = "-"
    equal_clean: str = "no"


@dataclass
class FaultReport:
    rows: list[Row] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)

    def row(self, fault: str) -> Row:
        r = Row(fault)
        self.rows.append(r)
        return r

    def figure(self, line: str) -> None:
        self.figures.append(line)

    def table(self) -> str:
        head = (
            "fault",
            "times injected",
            "survived",
            "rounds lost",
            "bytes re-sent",
            "final checkpoint equal to clean run",
        )
        body = [
            (
                r.fault,
                str(r.injected),
                "yes" if r.survived else "NO",
                "-" if r.rounds_lost is None else str(r.rounds_lost),
                r.bytes_resent,
                r.equal_clean,
            )
            for r in self.rows
        ]
        widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]

        def line(cells: list[str]) -> str:
            return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

        out = [line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
        out += [line(b) for b in body]
        if self.figures:
            out += ["", "Measured:"] + [f"- {f}" for f in self.figures]
        return "\n".join(out)


def _report(config: pytest.Config) -> FaultReport:
    if _REPORT not in config.stash:
        config.stash[_REPORT] = FaultReport()
    return config.stash[_REPORT]


@pytest.fixture
def fault_report(request: pytest.FixtureRequest) -> FaultReport:
    return _report(request.config)


@pytest.hookimpl(trylast=True)
def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:  # type: ignore[no-untyped-def]
    if _REPORT not in config.stash or not config.stash[_REPORT].rows:
        return
    text = config.stash[_REPORT].table()
    terminalreporter.section("fault injection summary")
    terminalreporter.write_line(text)
    out = Path(os.environ.get("DVLA_FAULT_REPORT", ROOT / "build" / "fault-report.md"))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text("# Fault injection summary\n\n" + text + "\n")
        terminalreporter.write_line(f"(written to {out})")
    except OSError as err:
        terminalreporter.write_line(f"(could not write {out}: {err})")


# ---------------------------------------------------------------------- the clean run
CLEAN_ROUNDS = 4


@dataclass
class CleanRun:
    state: Path
    config: Path

    def master(self, round: int) -> bytes:
        assert round <= CLEAN_ROUNDS, f"the clean run has {CLEAN_ROUNDS} rounds"
        return harness.master_bytes(self.state, round)


@pytest.fixture(scope="session")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Iterator[CleanRun]:
    """One clean federation of site-0 and site-1 (no proxy, no fault)."""
    tmp = tmp_path_factory.mktemp("clean")
    cfg = harness.config(tmp, CLEAN_ROUNDS)
    procs: list = []
    lab = harness.Lab(tmp, procs, cfg)
    try:
        lab.start_server()
        sites = [lab.start_site("site-0")]
        harness.wait_for(
            lambda: harness.ckpt_dir(lab.state, 0).exists(), 60, "the initial global", procs
        )
        sites.append(lab.start_site("site-1"))
        harness.finish([*sites, lab.server])
        run = CleanRun(lab.state, cfg)
        # The replay reproduces the clean run bit for bit (so it can stand in for runs
        # whose membership differs by design).
        ref = harness.reference_master(cfg, [["site-0", "site-1"]] * CLEAN_ROUNDS)
        assert harness.bit_equal(ref, harness.read_master(lab.state, CLEAN_ROUNDS, cfg))
        yield run
    finally:
        for p in procs:
            p.kill()
