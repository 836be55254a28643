"""`decent-vla report` from the LIBERO evaluations a run holds: success per evaluated
round beside the losses, and the paper's Tables I-V with their own arithmetic (the best
round; Table III pooled over every site's personalized episodes; Table V the mean of the
four LIBERO-PRO axes, Base apart)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save_file

from dvla.common.config import PartitionConfig
from dvla.common.partition import EpisodeInfo, partition
from dvla.eval.results import EpisodeResult, results_document, write_results
from dvla.experiment.paper_tables import table
from dvla.experiment.report import ReportError, build_report
from tests.unit.test_report import LEROBOT_CONFIG, make_run, round_line

SUITES = ["libero_spatial", "libero_object", "libero_goal", "libero_10"]


def _eps(
    rate_by_suite: dict[str, float], n: int = 10, tasks: int = 1, instruction: str = "do it"
) -> list[EpisodeResult]:
    """n episodes on each of ``tasks`` tasks per suite; the first rate * n of each win."""
    out = []
    for suite, rate in rate_by_suite.items():
        wins = round(rate * n)
        out += [
            EpisodeResult(suite, t, i, i < wins, 10, 0.1, f"{instruction} {t}", variant="base")
            for t in range(tasks)
            for i in range(n)
        ]
    return out


def _partition(run: Path, names_by_site: list[list[str]]) -> None:
    """RUN/partition.json giving site-K the tasks named names_by_site[K]."""
    names = [n for site in names_by_site for n in site]
    clients = [[names.index(n) for n in site] for site in names_by_site]
    cfg = PartitionConfig(scheme="explicit", num_clients=len(clients), clients=clients)
    eps = [EpisodeInfo(i, (i,), 10) for i in range(len(names))]
    manifest = partition(eps, len(names), cfg, task_names=names)
    (run / "partition.json").write_text(manifest.to_json())


def _write(d: Path, eps: list[EpisodeResult], **meta: object) -> None:
    d.mkdir(parents=True, exist_ok=True)
    write_results(d, results_document(eps, {"round": 0, **meta}))


@pytest.fixture
def run(tmp_path: Path) -> Path:
    r = make_run(
        tmp_path,
        "fed",
        [round_line(i, 1.0 / i) for i in (1, 2, 3)],
        config=LEROBOT_CONFIG,
    )
    ev = r / "eval"
    _write(ev / "round-1", _eps(dict.fromkeys(SUITES, 0.5)))
    _write(ev / "round-3", _eps({"libero_spatial": 0.9, "libero_object": 1.0,
                                 "libero_goal": 0.8, "libero_10": 0.7}))  # fmt: skip
    # Personalized: unequal episode counts, so pooling differs from a mean of rates.
    _write(ev / "round-3" / "site-0", _eps({"libero_spatial": 1.0}, n=30, instruction="a"))
    _write(ev / "round-3" / "site-1", _eps({"libero_goal": 0.0}, n=10, instruction="b"))
    _partition(r, [["a 0"], ["b 0"]])
    for axis, rate in zip(
        ["language", "object", "position", "task"], [0.9, 0.8, 0.4, 0.1], strict=True
    ):
        _write(ev / "round-3" / f"robust-{axis}", _eps({"libero_spatial": rate}))
    ckpt = r / "server" / "checkpoints" / "round-000003"
    ckpt.mkdir(parents=True)
    manifest = [{"name": "a", "shape": [1000, 1000], "dtype": "float32"},
                {"name": "b", "shape": [500], "dtype": "float32"}]  # fmt: skip
    (ckpt / "meta.json").write_text(json.dumps({"manifest": manifest}))
    personal = r / "sites" / "site-0" / "personal"
    personal.mkdir(parents=True)
    save_file({"p": np.zeros((300, 1000), np.float32)}, str(personal / "personal.safetensors"))
    return r


def _rows(text: str) -> dict[str, list[str]]:
    out = {}
    for line in text.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        out[cells[0]] = cells[1:]
    return out


def test_rounds_table_shows_success_of_evaluated_rounds(run: Path) -> None:
    rows = _rows(build_report([run]).text.split("\n\n")[1])
    assert rows["1"][1] == "50.00% (10 ep/task, step cap standard, partial)"
    assert rows["2"][1] == "-" and rows["3"][1].startswith("85.00% (")


def test_table_i_and_iv_score_the_best_round(run: Path) -> None:
    rows = _rows(table("I", [run]))
    # One task per suite: every score is partial (*), with episodes per task and step cap.
    assert rows["Federated (fed)"] == [
        "90.00*", "100.00*", "80.00*", "70.00*", "85.00*", "10", "standard"
    ]  # fmt: skip
    assert _rows(table("IV", [run]))["fedavg (fed)"][-3:] == ["85.00*", "10", "standard"]


def test_table_ii_and_iii_count_parameters_and_pool_personal_episodes(run: Path) -> None:
    assert _rows(table("II", [run]))["lora r64 (fed)"] == [
        "1.00 M", "2.00 MB", "2.00 MB / 2.00 MB", "85.00*", "10", "standard"
    ]  # fmt: skip
    row = _rows(table("III", [run]))["lora r64 (fed)"]
    assert row[:3] == ["1.00 M", "0.30 M", "2.00 MB"]
    assert row[3] == "75.00"  # 30 of 40 episodes; the mean of the two sites would be 50
    assert row[4:] == ["10-30", "standard"]


def test_table_ii_wire_column_is_each_direction_under_the_run_codecs(run: Path) -> None:
    """1,000,500 parameters (the checkpoint manifest): int8, block 256, is 3,909 records of
    4 + 256 bytes up; NF4, block 64, is 15,633 records of 4 + 32 bytes down."""
    config = run / "config.yaml"
    config.write_text(config.read_text() + "transfer: {delta_codec: int8, broadcast_codec: nf4}\n")
    text = table("II", [run])
    assert 3_909 * 260 == 1_016_340 and 15_633 * 36 == 562_788
    assert _rows(text)["lora r64 (fed)"][:3] == ["1.00 M", "2.00 MB", "1.02 MB / 562.79 kB"]
    assert "before compression; zstd may shrink each further" in text


def test_table_v_overall_is_the_mean_of_the_four_axes(run: Path) -> None:
    row = _rows(table("V", [run]))["Federated (fed)"]
    assert row == ["85.00*", "90.00*", "80.00*", "40.00*", "10.00*", "55.00*", "10", "standard"]


def test_unknown_table_and_missing_scores(run: Path, tmp_path: Path) -> None:
    with pytest.raises(ReportError, match="valid: I, II, III, IV, V"):
        table("VI", [run])
    bare = make_run(tmp_path, "bare", [round_line(1, 1.0)], config=LEROBOT_CONFIG)
    assert _rows(table("V", [bare]))["Federated (bare)"] == ["-"] * 8


def test_full_evaluation_is_unmarked_and_a_smoke_one_is_partial(tmp_path: Path) -> None:
    full = make_run(tmp_path, "full", [round_line(1, 1.0)], config=LEROBOT_CONFIG)
    _write(full / "eval" / "round-1", _eps(dict.fromkeys(SUITES, 0.5), n=10, tasks=10))
    text = table("I", [full])
    assert _rows(text)["Federated (full)"] == ["50.00"] * 5 + ["10", "standard"]
    assert "*" not in text.replace("**smolvla**", "") and "Notes" not in text
    # A 4-episode, 5-step smoke evaluation of one task: not printed like a full one.
    smoke = make_run(tmp_path, "smoke", [round_line(1, 1.0)], config=LEROBOT_CONFIG)
    eps = _eps({"libero_spatial": 0.0}, n=4)
    _write(smoke / "eval" / "round-1", eps, max_steps=5)
    text = table("I", [smoke])
    assert _rows(text)["Federated (smoke)"] == ["0.00*", "-", "-", "-", "0.00*", "4", "5"]
    note = next(x for x in text.splitlines() if x.startswith("- Federated (smoke)"))
    assert "4 episodes per task < 10" in note and "libero_spatial 1/10 tasks" in note
    assert "libero_spatial step cap 5 < 280" in note and "libero_goal 0/10 tasks" in note
    assert _rows(table("II", [smoke]))["lora r64 (smoke)"][2:] == ["-", "0.00*", "4", "5"]


def test_table_iii_pools_only_sites_scored_on_their_own_tasks(run: Path) -> None:
    site0 = run / "eval" / "round-3" / "site-0"
    # site-0's model scored on site-1's task (a cross-site evaluation in its folder).
    _write(site0, _eps({"libero_goal": 1.0}, n=10, instruction="b"), site="site-0")
    text = table("III", [run])
    assert _rows(text)["lora r64 (fed)"][3:] == ["-", "-", "-"]
    assert (
        "- lora r64 (fed), Personalized success: - because round 3: site-0 was scored on "
        "1 task(s) that are not its own"
    ) in text
    # A site of the partition that was not scored at all.
    _write(site0, _eps({"libero_spatial": 1.0}, n=10, instruction="a"), site="site-0")
    (run / "eval" / "round-3" / "site-1" / "results.json").unlink()
    assert "site-1 of the partition not scored" in table("III", [run])
    # Without the partition the sites' own tasks are unknown: nothing is pooled.
    (run / "partition.json").unlink()
    assert "partition.json names no tasks" in table("III", [run])
