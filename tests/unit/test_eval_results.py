"""Success rates, best round and result files of an evaluation, on fixed inputs."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from dvla.eval.results import (
    EpisodeResult,
    best_over_rounds,
    best_round,
    markdown_table,
    prometheus_text,
    results_document,
    success_by_suite,
    success_by_task,
    success_overall,
    write_results,
)
from dvla.eval.tasks import parse_task_filter


def ep(suite: str, task: int, episode: int, success: bool) -> EpisodeResult:
    return EpisodeResult(
        suite=suite,
        task_id=task,
        episode=episode,
        success=success,
        steps=10,
        seconds=1.0,
        instruction=f"do {suite} {task}",
    )


# spatial:0 2/2, spatial:1 0/2, goal:3 1/4  ->  spatial 2/4, goal 1/4, overall 3/8
EPISODES = [
    ep("libero_spatial", 0, 0, True),
    ep("libero_spatial", 0, 1, True),
    ep("libero_spatial", 1, 0, False),
    ep("libero_spatial", 1, 1, False),
    ep("libero_goal", 3, 0, True),
    ep("libero_goal", 3, 1, False),
    ep("libero_goal", 3, 2, False),
    ep("libero_goal", 3, 3, False),
]


def test_success_rates_by_task_suite_and_overall() -> None:
    assert success_by_task(EPISODES) == {
        "libero_goal:3": 0.25,
        "libero_spatial:0": 1.0,
        "libero_spatial:1": 0.0,
    }
    assert success_by_suite(EPISODES) == {"libero_goal": 0.25, "libero_spatial": 0.5}
    assert success_overall(EPISODES) == 3 / 8
    # Order of the episodes does not matter.
    assert success_by_task(EPISODES[::-1]) == success_by_task(EPISODES)


def test_no_episodes_is_an_error_not_a_zero() -> None:
    with pytest.raises(ValueError, match="at least one episode"):
        success_overall([])


def test_best_round_is_the_highest_score_earliest_on_ties() -> None:
    assert best_round({10: 0.5, 20: 0.75, 30: 0.75, 40: 0.6}) == (20, 0.75)
    assert best_round({5: 0.0}) == (5, 0.0)
    with pytest.raises(ValueError, match="no evaluated rounds"):
        best_round({})


def test_result_files(tmp_path: Path) -> None:
    doc = results_document(
        EPISODES, {"round": 7, "variant": "base", "replan_steps": 10, "image_size": 256}
    )
    paths = write_results(tmp_path, doc)
    back = json.loads(paths["json"].read_text())
    assert back["success_overall"] == 3 / 8 and back["num_episodes"] == 8
    assert back["episodes"][0] == asdict(EPISODES[0])
    md = markdown_table(back)
    assert "| libero_spatial | 4 | 50.00 |" in md and "| **overall** | 8 | **37.50** |" in md
    assert (
        "episodes per task: 2-4; step cap: standard; **partial**: 2-4 episodes per task < 10; "
        "libero_goal 1/10 tasks; libero_spatial 2/10 tasks"
    ) in md
    capped = markdown_table({**back, "max_steps": 5})
    assert "step cap: 5;" in capped and "libero_goal step cap 5 < 300" in capped
    prom = prometheus_text(back).decode()
    assert 'dvla_eval_success_rate{suite="libero_goal",variant="base"} 0.25' in prom
    assert 'dvla_eval_success_rate{suite="all",variant="base"} 0.375' in prom
    assert "dvla_eval_round 7.0" in prom  # the round is a value, never a label
    assert paths["prometheus"].read_bytes() == prometheus_text(back)


def test_best_over_rounds_reads_the_global_results(tmp_path: Path) -> None:
    for round_, wins in ((1, 1), (2, 3), (3, 2)):
        eps = [ep("libero_spatial", 0, e, e < wins) for e in range(4)]
        write_results(
            tmp_path / f"round-{round_}",
            results_document(eps, {"round": round_, "variant": "base"}),
        )
    # A personalized result of a later round is not a global score.
    site = [ep("libero_spatial", 0, e, True) for e in range(4)]
    write_results(
        tmp_path / "round-3" / "site-0",
        results_document(site, {"round": 3, "site": "site-0", "variant": "base"}),
    )
    best = best_over_rounds(tmp_path)
    assert best is not None and (best["best_round"], best["best_success"]) == (2, 0.75)
    assert json.loads((tmp_path / "best.json").read_text()) == best
    assert best_over_rounds(tmp_path / "nothing") is None


def test_task_filter() -> None:
    suites = ["libero_spatial", "libero_goal"]
    assert parse_task_filter(None, suites) == {"libero_spatial": None, "libero_goal": None}
    assert parse_task_filter("libero_spatial:0", suites) == {"libero_spatial": {0}}
    assert parse_task_filter("libero_goal:3-5,libero_goal:9,libero_10", suites) == {
        "libero_goal": {3, 4, 5, 9},
        "libero_10": None,
    }
    assert parse_task_filter("libero_object,libero_object:2", suites) == {"libero_object": None}
    with pytest.raises(ValueError, match="valid suites: libero_spatial"):
        parse_task_filter("libero_90:1", suites)
    with pytest.raises(ValueError, match="SUITE:FIRST-LAST"):
        parse_task_filter("libero_goal:x", suites)


def test_a_full_evaluation_says_so() -> None:
    eps = [ep("libero_goal", t, e, e < 3) for t in range(10) for e in range(10)]
    md = markdown_table(results_document(eps, {"round": 1, "max_steps": None}))
    assert "episodes per task: 10; step cap: standard; full protocol" in md


def test_cross_site_document_table_and_heatmap(tmp_path: Path) -> None:
    from PIL import Image

    from dvla.eval.cross_site import cross_site_document, heatmap_size, write_cross_site

    tasks = {"site-0": {"libero_goal": {0}}, "site-1": {"libero_goal": {1}}, "site-2": {}}
    scored = {
        # site-0's own model: 3/4 on its task, 1/4 on site-1's; site-1 kept no personal
        # part (its model is the global one); nobody has tasks of site-2.
        "site-0": [
            ep("libero_goal", t, e, e < (3 if t == 0 else 1)) for t in (0, 1) for e in range(4)
        ],
        "site-1": [ep("libero_goal", t, e, e < 2) for t in (0, 1) for e in range(4)],
        "global": [ep("libero_goal", t, e, e < 2) for t in (0, 1) for e in range(4)],
    }
    personalized = {"site-0": True, "site-1": False, "site-2": True}
    doc = cross_site_document(4, scored, tasks, personalized, max_steps=None)
    assert doc["success"]["site-0"] == {"site-0": 0.75, "site-1": 0.25, "site-2": None}
    assert doc["success"]["global"] == {"site-0": 0.5, "site-1": 0.5, "site-2": None}
    assert doc["partial"] == ["4 episodes per task < 10"]
    paths = write_cross_site(tmp_path, doc)
    md = paths["markdown"].read_text()
    assert (
        "| site-0 | 75.00 | 25.00 | - |" in md and "| site-1 (global) | 50.00 | 50.00 | - |" in md
    )
    assert json.loads(paths["json"].read_text()) == doc
    with Image.open(paths["png"]) as img:
        assert img.format == "PNG" and img.size == heatmap_size(3)
