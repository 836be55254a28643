"""Evaluation inside an experiment: every ``eval.every_n_rounds``-th round, in its own process.

The launcher calls ``RoundEvaluator.poll`` from its watch loop. When the server's
rounds.jsonl shows a new round due for evaluation, the round's checkpoint (and, for
personalized evaluation, each site's personal part) is pinned under RUN/eval/round-N/ (a
hard link where possible: the server prunes old checkpoints, and a link keeps the file
alive without a copy) and ``decent-vla eval RUN --round N`` is queued. One evaluation
runs at a time, as a child process with its own log: the server and the sites never wait
for it, so evaluation never blocks aggregation.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections import deque
from collections.abc import Callable
from pathlib import Path

import structlog

from dvla.common.config import ExperimentConfig, LerobotBackendConfig
from dvla.common.state_layout import MASTER_FILE, StateLayout

log = structlog.get_logger("dvla.eval")
PERSONAL_FILE = "personal.safetensors"


def _pin(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        return
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    try:
        os.link(src, tmp)
    except OSError:  # another file system, or no hard links: copy
        shutil.copy2(src, tmp)
    os.replace(tmp, dst)


def completed_rounds(run: Path) -> list[int]:
    path = StateLayout(run / "server").rounds_jsonl
    if not path.is_file():
        return []
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return [int(r["round"]) for r in rows]


class RoundEvaluator:
    def __init__(
        self, exp: ExperimentConfig, run: Path, sites: list[str], decent_vla: str | None = None
    ) -> None:
        self.exp, self.run, self.every = exp, run, exp.eval.every_n_rounds
        self.sites = sites if exp.eval.personalized else []
        self.bin = decent_vla or str(Path(sys.executable).parent / "decent-vla")
        self.seen: set[int] = set()
        self.queue: deque[list[str]] = deque()
        self.current: subprocess.Popen[bytes] | None = None
        self.current_argv: list[str] = []
        self.failed: list[str] = []

    def _due(self) -> list[int]:
        return [r for r in completed_rounds(self.run) if r % self.every == 0 and r not in self.seen]

    def _pin_round(self, round_: int) -> None:
        ckpt = StateLayout(self.run / "server").checkpoint_master(round_)
        _pin(ckpt, self.run / "eval" / f"round-{round_}" / MASTER_FILE)
        for site in self.sites:
            live = self.run / "sites" / site / "personal"
            pinned = self.run / "eval" / f"round-{round_}" / site / "personal"
            # normalizer.json: the statistics the site trains with (its export's, per_site).
            for name in (PERSONAL_FILE, "personal.json", "normalizer.json"):
                if (live / name).is_file():
                    _pin(live / name, pinned / name)

    def poll(self) -> list[int]:
        """Queue the rounds that became due; start the next evaluation when none runs."""
        due = self._due()
        for round_ in due:
            self.seen.add(round_)
            try:
                self._pin_round(round_)
            except OSError as err:  # pruned before we saw it: report, never stop the run
                log.warning("eval.round_missed", round=round_, error=str(err))
                continue
            base = [self.bin, "eval", str(self.run), "--round", str(round_), "--quiet"]
            self.queue += [[*base, "--site", s] for s in self.sites] or [base]
        self._start_next()
        return due

    def _start_next(self) -> None:
        if self.current is not None and self.current.poll() is not None:
            if self.current.returncode != 0:
                self.failed.append(" ".join(self.current_argv))
            self.current = None
        if self.current is None and self.queue:
            argv = self.queue.popleft()
            name = f"eval-round-{argv[4]}" + (f"-{argv[-1]}" if "--site" in argv else "")
            logf = open(self.run / "logs" / f"{name}.log", "ab")  # noqa: SIM115 (child's)
            self.current = subprocess.Popen(
                argv,
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
            )
            self.current_argv = argv
            logf.close()
            log.info("eval.scheduled", argv=argv[2:], pid=self.current.pid)

    def pending(self) -> int:
        return len(self.queue) + (self.current is not None and self.current.poll() is None)

    def drain(self, note: Callable[[str], None], poll_s: float = 2.0) -> None:
        """After the run: let the queued evaluations finish (their results are the score)."""
        import time

        self.poll()
        if self.pending():
            note(
                f"evaluating {self.pending()} queued round checkpoint(s); results under "
                f"{self.run / 'eval'} (Ctrl-C stops them, decent-vla eval reruns them)"
            )
        try:
            while self.pending():
                self._start_next()
                time.sleep(poll_s)  # a wait on a child process, not synchronisation
        except KeyboardInterrupt:
            if self.current is not None and self.current.poll() is None:
                self.current.terminate()
            raise
        self._start_next()
        for argv in self.failed:
            note(f"evaluation failed: {argv} (see {self.run / 'logs'})")


def make_round_evaluator(
    exp: ExperimentConfig, run: Path, sites: list[str]
) -> RoundEvaluator | None:
    """None unless the experiment evaluates during the run (lerobot backend only)."""
    if exp.eval.every_n_rounds <= 0 or not isinstance(exp.backend, LerobotBackendConfig):
        return None
    return RoundEvaluator(exp, run, sites)
