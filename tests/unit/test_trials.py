"""Operator-judged trials: recorded beside the run, refused when wrong or torn, and turned
into the paper's real-robot bars and stage-wise rates by decent-vla report."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import pytest

from dvla.eval.real_to_sim import Layout, SimEpisode, write_sim_trials
from dvla.eval.trials import TrialError, read_trials, trials_file
from dvla.experiment.cli import main
from dvla.experiment.report import PNG_MAGIC
from tests.unit.test_report import NUMPY_CONFIG, make_run, round_line

TASK = "put the red cube on top of the green cube"
OTHER = "put the green cube on top of the red cube"


@pytest.fixture
def fed(tmp_path: Path) -> Path:
    return make_run(tmp_path, "so101_fed", [round_line(1, 0.5)])


@pytest.fixture
def cent(tmp_path: Path) -> Path:
    one = NUMPY_CONFIG.replace("num_clients: 2", "num_clients: 1")
    return make_run(tmp_path, "so101_cent", [round_line(1, 0.4)], config=one)


def trial(run: Path, site: str, task: str, result: str, *more: str) -> int:
    return main(["trial", str(run), "--site", site, "--task", task, "--result", result, *more])


def test_a_trial_is_appended_as_one_json_line_and_read_back(
    fed: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert trial(fed, "site-a", TASK, "pass", "--stage", "success", "--operator", "ana") == 0
    assert "trial 1 recorded" in capsys.readouterr().out
    assert trial(fed, "site-a", TASK, "fail", "--stage", "transport", "--round", "3") == 0
    assert "0/1 pass" in capsys.readouterr().out  # round 3 is another policy
    data = trials_file(fed).read_bytes()
    assert data.count(b"\n") == 2 and data.endswith(b"\n")
    first = json.loads(data.splitlines()[0])
    assert first["v"] == 1 and first["policy"] == "final_policy" and first["round"] == "final"
    got = read_trials(fed)
    assert [(t.site, t.task, t.result, t.stage, t.round) for t in got] == [
        ("site-a", TASK, "pass", "success", "final"),
        ("site-a", TASK, "fail", "transport", 3),
    ]
    assert got[0].operator == "ana" and got[0].setting == "real" and got[0].timestamp.endswith("Z")
    assert got[1].policy == "eval/round-3/policy"


@pytest.mark.parametrize(
    "args, error",
    [
        (["--site", " ", "--task", TASK, "--result", "pass"], "site must be a non-empty"),
        (["--site", "a", "--task", "", "--result", "pass"], "task must be a non-empty"),
        (
            ["--site", "a", "--task", TASK, "--result", "pass", "--stage", "transport"],
            "contradicts",
        ),
        (["--site", "a", "--task", TASK, "--result", "fail", "--stage", "success"], "contradicts"),
        (["--site", "a", "--task", TASK], "needs --result"),
        (["--site", "a", "--task", TASK, "--result", "fail", "--perturbation-cm", "-1"], ">= 0"),
        (["--import", "x.jsonl", "--site", "a"], "--import takes no --site"),
    ],
)
def test_bad_trials_are_refused_and_nothing_is_written(
    fed: Path, capsys: pytest.CaptureFixture[str], args: list[str], error: str
) -> None:
    assert main(["trial", str(fed), *args]) == 2
    assert error in capsys.readouterr().err
    assert not trials_file(fed).exists()


def test_a_directory_that_is_not_a_run_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert trial(tmp_path, "site-a", TASK, "pass") == 2
    assert "not a run directory" in capsys.readouterr().err


def _record(run: str, **over: object) -> str:
    rec = {
        "run": run,
        "round": "final",
        "policy": "final_policy",
        "site": "site-a",
        "task": TASK,
        "result": "fail",
        "setting": "sim",
        "stage": "contact",
        "perturbation_cm": 1.0,
        "timestamp": "2026-12-24T10:00:00Z",
    }
    return json.dumps({**rec, **over})


def test_import_appends_all_records_or_none(
    fed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "sim.jsonl"
    good.write_text(_record("so101_fed") + "\n" + _record("so101_fed", site="site-b") + "\n")
    assert main(["trial", str(fed), "--import", str(good)]) == 0
    assert "2 trial(s) imported" in capsys.readouterr().out
    bad = tmp_path / "bad.jsonl"
    lines = [_record("so101_fed"), _record("so101_fed"), "{not json", _record("so101_fed")]
    bad.write_text("\n".join(lines) + "\n")
    assert main(["trial", str(fed), "--import", str(bad)]) == 2
    assert f"{bad}:3: not JSON" in capsys.readouterr().err
    other = tmp_path / "other.jsonl"
    other.write_text(_record("so101_fed") + "\n" + _record("someone_else") + "\n")
    assert main(["trial", str(fed), "--import", str(other)]) == 2
    assert "record 2 names run 'someone_else'" in capsys.readouterr().err
    unknown = tmp_path / "unknown.jsonl"
    unknown.write_text(_record("so101_fed", stage="grasp") + "\n")
    assert main(["trial", str(fed), "--import", str(unknown)]) == 2
    assert f"{unknown}:1: stage is 'grasp'" in capsys.readouterr().err
    assert len(read_trials(fed)) == 2  # only the good file's


def test_a_torn_last_line_is_reported_and_never_appended_after(
    fed: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert trial(fed, "site-a", TASK, "pass") == 0
    path = trials_file(fed)
    whole = path.read_bytes()
    path.write_bytes(whole + whole[:40])  # a crash mid-write of the second record
    with pytest.raises(TrialError, match=r"trials.jsonl:2: the last line has no newline"):
        read_trials(fed)
    capsys.readouterr()
    assert trial(fed, "site-a", TASK, "fail") == 2
    assert "trials.jsonl:2: the last line has no newline" in capsys.readouterr().err
    assert path.read_bytes() == whole + whole[:40]  # untouched
    assert main(["report", str(fed)]) == 2  # the report says so too, rather than skip it
    assert "trials.jsonl:2: the last line has no newline" in capsys.readouterr().err


def _judge(run: Path, site: str, task: str, passes: int, total: int) -> None:
    for i in range(total):
        assert trial(run, site, task, "pass" if i < passes else "fail") == 0


def test_report_builds_the_real_robot_bars_per_site_and_task(
    fed: Path, cent: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _judge(fed, "site-a", TASK, 7, 10)  # 70 %
    _judge(fed, "site-b", TASK, 4, 10)  # 40 %
    _judge(cent, "site-a", TASK, 9, 10)
    _judge(cent, "site-b", OTHER, 5, 10)
    out = tmp_path / "report"
    capsys.readouterr()
    assert main(["report", str(fed), str(cent), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Real-world success (%) by site" in printed and "70.0 (7/10)" in printed
    doc = json.loads((out / "trials.json").read_text())
    assert [m["label"] for m in doc["models"]] == [
        "federated (so101_fed)",
        "centralized (so101_cent)",
    ]
    site = doc["by_site"]
    assert site["site-a"]["federated (so101_fed)"] == {"passed": 7, "total": 10}
    assert site["site-b"]["federated (so101_fed)"] == {"passed": 4, "total": 10}
    assert site["all"]["federated (so101_fed)"] == {"passed": 11, "total": 20}  # 55 %
    assert site["all"]["centralized (so101_cent)"] == {"passed": 14, "total": 20}  # 70 %
    assert doc["by_task"][OTHER]["federated (so101_fed)"] == {"passed": 0, "total": 0}
    assert "| all " in (out / "trials.md").read_text()
    for png in ("trials_sites.png", "trials_tasks.png"):
        assert (out / png).read_bytes()[:8] == PNG_MAGIC
    assert not (out / "trials_stages.png").exists()  # no stage was recorded


class _Stages:
    """A stand-in scorer with fixed outcomes: the real one is Isaac Sim + RoboLab."""

    def __init__(self, by_amplitude: dict[float, list[str]]) -> None:
        self.by_amplitude, self.seen = by_amplitude, []

    def score(
        self, policy_dir: Path, layouts: Sequence[Layout], amplitude_cm: float
    ) -> Iterable[SimEpisode]:
        self.seen.append((policy_dir.name, len(layouts), amplitude_cm))
        for i, stage in enumerate(self.by_amplitude[amplitude_cm]):
            yield SimEpisode(layout=i, task=layouts[i % len(layouts)].task, stage=stage)


def test_real_to_sim_episodes_become_stage_wise_rates(
    fed: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scorer = _Stages(
        {
            0.0: ["none", "contact", "transport", "success"],  # >= contact 75, transport 50
            5.0: ["none", "none", "contact", "transport", "none"],
        }
    )
    layouts = [Layout(TASK, {"red": (0.1, 0.2), "green": (0.15, 0.2)}), Layout(OTHER)]
    write_sim_trials(fed, scorer, layouts, site="site-a", amplitudes_cm=(0.0, 5.0))
    assert scorer.seen == [("final_policy", 2, 0.0), ("final_policy", 2, 5.0)]
    got = read_trials(fed)
    assert [t.setting for t in got] == ["sim"] * 9 and [t.passed for t in got].count(True) == 1
    assert got[0].note == "layout 0" and got[4].perturbation_cm == 5.0
    out = tmp_path / "r"
    assert main(["report", str(fed), "--out", str(out)]) == 0
    rows = json.loads((out / "trials.json").read_text())["stages"]
    assert [(r["perturbation_cm"], r["episodes"]) for r in rows] == [(0.0, 4), (5.0, 5)]
    assert (rows[0]["contact"], rows[0]["transport"], rows[0]["success"]) == (75.0, 50.0, 25.0)
    assert (rows[1]["contact"], rows[1]["transport"], rows[1]["success"]) == (40.0, 20.0, 0.0)
    assert (out / "trials_stages.png").read_bytes()[:8] == PNG_MAGIC
    assert not (out / "trials_sites.png").exists()  # no real trial: no real-world bars
    assert "| federated (so101_fed) | sim     | 5" in (out / "trials.md").read_text()
