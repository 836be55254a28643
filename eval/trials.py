"""Operator-judged rollouts of a run's policy, recorded beside the run.

The paper scores its real-robot models by hand (Sec. IV, "Evaluation in the real world"):
every model on all six tasks at every site, 10 trials per task judged pass/fail by the
operator, 60 episodes per site. Running the policy on the arm stays lerobot's job
(``lerobot-rollout --policy.path=RUN/final_policy``); ``decent-vla trial`` records what the
operator saw, and ``decent-vla report`` turns the records into the paper's bars and the
stage-wise rates (experiment/trial_report.py). The real-to-sim harness writes the same
records with ``setting: sim`` (eval/real_to_sim.py) and hands them to ``--import``.

``RUN/trials/trials.jsonl`` holds one JSON object per episode (``Trial.to_json``). Each
record is appended with one ``write`` of the whole line to a file opened ``O_APPEND`` and
then fsynced, so a crash leaves at worst one torn last line; that line is reported (with
its number) by the next read or append, never dropped in silence, and nothing is appended
after it until someone repairs the file.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

TRIALS_DIR = "trials"
TRIALS_FILE = "trials.jsonl"
VERSION = 1
RESULTS = ("pass", "fail")
# The paper's stages (Sec. IV, real-to-sim): the furthest a rollout reaches. "none": not
# even contact. Ordered: a rollout that reached transport also reached contact.
STAGES = ("none", "contact", "transport", "success")
SETTINGS = ("real", "sim")
FINAL = "final"
MAX_TEXT = 500  # a site id, a task instruction, an operator's name or note


class TrialError(ValueError):
    """A trial record or trials file that is refused; the message names the line."""


@dataclass(frozen=True)
class Trial:
    run: str  # the run directory's name
    round: int | str  # the federated round of the policy, or "final"
    policy: str  # the policy directory, relative to the run (or absolute)
    site: str
    task: str
    result: str  # pass | fail
    setting: str = "real"  # real | sim
    stage: str | None = None  # the furthest stage reached, when judged
    perturbation_cm: float | None = None  # sim: the cubes' displacement amplitude
    operator: str | None = None
    timestamp: str = ""  # ISO 8601, UTC; filled in by new()
    note: str | None = None

    @property
    def passed(self) -> bool:
        return self.result == "pass"

    def to_json(self) -> str:
        return json.dumps({"v": VERSION, **asdict(self)}, sort_keys=True, allow_nan=False)


def policy_path(round_: int | None) -> str:
    """Where a run's policy lives: the final export, or a round's (decent-vla eval)."""
    return "final_policy" if round_ is None else f"eval/round-{round_}/policy"


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def _text(obj: Mapping[str, Any], key: str, where: str, optional: bool = False) -> str | None:
    value = obj.get(key)
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value.strip():
        raise TrialError(f"{where}: {key} must be a non-empty string, got {value!r}")
    if len(value) > MAX_TEXT or "\n" in value:
        raise TrialError(f"{where}: {key} must be one line of at most {MAX_TEXT} characters")
    return value.strip()


def _choice(obj: Mapping[str, Any], key: str, valid: tuple[str, ...], where: str) -> str:
    value = obj.get(key)
    if value not in valid:
        raise TrialError(f"{where}: {key} is {value!r}; valid: {', '.join(valid)}")
    return str(value)


_FIELDS = {f for f in Trial.__dataclass_fields__} | {"v"}


def parse_trial(obj: Any, where: str) -> Trial:
    """A validated Trial from one decoded record; ``where`` names it in errors."""
    if not isinstance(obj, dict):
        raise TrialError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - _FIELDS)
    if unknown:
        raise TrialError(f"{where}: unknown keys {unknown}; valid: {', '.join(sorted(_FIELDS))}")
    if obj.get("v", VERSION) != VERSION:
        raise TrialError(f"{where}: record version {obj.get('v')!r}; this reader knows {VERSION}")
    round_ = obj.get("round")
    if round_ != FINAL and (not isinstance(round_, int) or isinstance(round_, bool) or round_ < 0):
        raise TrialError(f"{where}: round must be a round number >= 0 or 'final', got {round_!r}")
    result = _choice(obj, "result", RESULTS, where)
    stage = obj.get("stage")
    if stage is not None:
        stage = _choice(obj, "stage", STAGES, where)
        # A completed, holding stack is a pass and a pass is a completed stack: the
        # operator's verdict and the furthest stage must tell one story.
        if (stage == "success") != (result == "pass"):
            raise TrialError(
                f"{where}: result {result!r} contradicts stage {stage!r} "
                "(stage success is a pass; a pass reached stage success)"
            )
    cm = obj.get("perturbation_cm")
    if cm is not None and (
        not isinstance(cm, int | float) or isinstance(cm, bool) or not math.isfinite(cm) or cm < 0
    ):
        raise TrialError(f"{where}: perturbation_cm must be a number >= 0, got {cm!r}")
    stamp = _text(obj, "timestamp", where)
    try:
        datetime.fromisoformat(str(stamp).replace("Z", "+00:00"))
    except ValueError:
        raise TrialError(f"{where}: timestamp {stamp!r} is not ISO 8601") from None
    return Trial(
        run=str(_text(obj, "run", where)),
        round=round_,
        policy=str(_text(obj, "policy", where)),
        site=str(_text(obj, "site", where)),
        task=str(_text(obj, "task", where)),
        result=result,
        setting=_choice({"setting": obj.get("setting", "real")}, "setting", SETTINGS, where),
        stage=stage,
        perturbation_cm=None if cm is None else float(cm),
        operator=_text(obj, "operator", where, optional=True),
        timestamp=str(stamp),
        note=_text(obj, "note", where, optional=True),
    )


def trials_file(run: Path) -> Path:
    return Path(run) / TRIALS_DIR / TRIALS_FILE


def parse_lines(data: bytes, source: str) -> list[Trial]:
    """Every record of a JSON-lines text; the first bad line is refused by number.

    A last line without its newline is a torn write (a crash mid-append) and is refused
    as such: it may be a whole record or half of one, and only a person can tell.
    """
    if data and not data.endswith(b"\n"):
        n = data.count(b"\n") + 1
        raise TrialError(
            f"{source}:{n}: the last line has no newline (a write torn by a crash?); "
            "check it, then complete or delete that line"
        )
    out = []
    for n, raw in enumerate(data.split(b"\n")[:-1] if data else [], start=1):
        if not raw.strip():
            continue
        try:
            obj = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise TrialError(f"{source}:{n}: not JSON ({err})") from None
        out.append(parse_trial(obj, f"{source}:{n}"))
    return out


def read_trials(run: Path) -> list[Trial]:
    """The run's trials ([] when none were recorded)."""
    path = trials_file(run)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    return parse_lines(data, str(path))


def append_trials(run: Path, trials: Iterable[Trial]) -> Path:
    """Append records to RUN/trials/trials.jsonl: one write per line, then fsync.

    The file is checked first (a torn or corrupt file is refused, not appended to) and
    every record is validated before the first byte is written.
    """
    lines = [t.to_json().encode() + b"\n" for t in trials]
    for i, line in enumerate(lines, start=1):
        parse_trial(json.loads(line), f"record {i}")
    path = trials_file(run)
    path.parent.mkdir(parents=True, exist_ok=True)
    read_trials(run)  # refuses a torn or corrupt file before it grows
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        for line in lines:
            if os.write(fd, line) != len(line):  # a full disk mid-line: said, not hidden
                raise OSError(f"{path}: short write; the last line is torn, repair it")
        os.fsync(fd)
    finally:
        os.close(fd)
    return path
