"""The figures bench/site_vs_lerobot_train.py reports (issue 28, item 2), from given runs:
medians, ratios, memory deltas, loss differences and the notes that explain them."""

from __future__ import annotations

import math
from typing import Any

import pytest

from bench.parity_summary import (
    first_batch_apart,
    first_diverging_step,
    format_table,
    format_update,
    loss_diff,
    notes,
    summarize,
)

GB = 10**9


def run(
    sps: float,
    rss_gb: float,
    losses: list[float],
    batches: list[list[int]] | None = None,
    gpu: int | None = None,
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "steps_per_s": sps,
        "peak_rss_bytes": int(rss_gb * GB),
        "losses": losses,
        "gpu_peak_bytes": gpu,
    }
    if batches is not None:
        out["batch_index"] = batches
    return out


B = [[0, 1], [2, 3], [4, 5]]


def test_medians_ratio_and_memory_delta_are_over_the_repeats() -> None:
    lt = [
        run(10.0, 1.0, [1.0, 2.0, 3.0], B),
        run(12.0, 1.2, [1.0, 2.0, 3.0], B),
        run(11.0, 1.1, [1.0, 2.0, 3.0], B),
    ]
    site = [
        run(9.0, 1.9, [1.0, 2.0, 3.0], B),
        run(13.0, 1.5, [1.0, 2.0, 3.0], B),
        run(10.0, 1.0, [1.0, 2.0, 3.0], B),
    ]
    row = summarize("smolvla", True, lt, site, loss_tol=1e-5)
    assert row["lerobot_steps_per_s"] == 11.0 and row["site_steps_per_s"] == 10.0
    assert row["ratio"] == pytest.approx(10.0 / 11.0)
    assert not row["speed_ok"]  # 0.909 < 0.95
    assert row["lerobot_peak_rss_bytes"] == int(1.2 * GB)  # the max, not the median
    assert row["site_peak_rss_bytes"] == int(1.9 * GB)
    assert row["rss_delta_gb"] == pytest.approx(0.7)
    assert not row["rss_ok"]  # 0.7 GB > 0.5 GB
    assert row["loss_max_abs_diff"] == 0.0 and row["loss_ok"]
    assert row["loss_first_diverging_step"] is None and row["batches_first_apart"] is None
    assert "lerobot_gpu_peak_bytes" not in row  # CPU runs record no GPU peak


def test_loss_diff_counts_from_the_first_step_apart_and_over_the_same_frames() -> None:
    lt = [run(10.0, 1.0, [1.0, 2.0, 3.0], [[0, 1], [2, 3], [4]])]  # a short last batch
    site = [run(10.0, 1.0, [1.0, 2.000004, 2.5], [[0, 1], [2, 3], [5, 6]])]
    row = summarize("groot", True, lt, site, loss_tol=1e-5)
    assert row["loss_max_abs_diff"] == pytest.approx(0.5) and not row["loss_ok"]
    assert row["loss_first_diverging_step"] == 2
    assert row["batches_first_apart"] == 2 and row["lerobot_batch_at_apart"] == 1
    assert row["loss_max_abs_diff_same_batches"] == pytest.approx(4e-6, rel=1e-3)
    assert notes([row]) == [
        "groot, aligned: the frames part at step 2 (lerobot-train's batch there has 1 "
        "frames); the loss diff over the steps before it is 4e-06."
    ]


def test_the_rng_note_needs_as_is_apart_from_step_0_and_aligned_equal() -> None:
    as_is = summarize(
        "pi05", False, [run(10, 1, [1.0, 2.0], B[:2])], [run(10, 1, [1.5, 2.0], B[:2])], 1e-5
    )
    aligned = summarize(
        "pi05", True, [run(10, 1, [1.2, 2.0], B[:2])], [run(10, 1, [1.2, 2.0], B[:2])], 1e-5
    )
    assert as_is["loss_first_diverging_step"] == 0
    (note,) = notes([as_is, aligned])
    assert note.startswith("pi05: as is, the losses differ from step 0 (max 0.5)")
    assert "the torch RNG state at the first update" in note
    # Aligned runs that still differ explain nothing.
    still = summarize(
        "pi05", True, [run(10, 1, [1.2, 2.0], B[:2])], [run(10, 1, [1.3, 2.0], B[:2])], 1e-5
    )
    assert notes([as_is, still]) == []


def test_the_table_marks_each_missed_target() -> None:
    row = summarize("smolvla", False, [run(10.0, 1.0, [1.0])], [run(9.0, 1.6, [1.25])], 1e-5)
    (line,) = format_table([row]).splitlines()[2:]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[:9] == [
        "smolvla",
        "as is",
        "10.00",
        "9.00",
        "0.900 !",
        "1.000",
        "1.600",
        "+0.600 !",
        "0.25 !",
    ]
    assert cells[9:] == ["0", "?", "?"]  # frames not recorded: nothing said about them


def test_sequences_of_different_lengths_never_match() -> None:
    assert math.isinf(loss_diff([1.0, 2.0], [1.0]))
    assert math.isinf(loss_diff([], []))
    assert first_diverging_step([1.0, 2.0], [1.0], tol=1e-5) == 1
    assert first_batch_apart([[1], [2]], [[1]]) == 1
    assert first_batch_apart([[1], [2]], [[1], [2]]) is None


def test_gpu_peaks_are_the_max_of_each_side() -> None:
    row = summarize(
        "smolvla",
        False,
        [run(1, 1, [1.0], gpu=3), run(1, 1, [1.0], gpu=5)],
        [run(1, 1, [1.0], gpu=4)],
        1e-5,
    )
    assert (row["lerobot_gpu_peak_bytes"], row["site_gpu_peak_bytes"]) == (5, 4)


def test_cpu_time_figures_are_medians_per_side() -> None:
    lt = [
        run(10, 1, [1.0, 1.0])
        | {"update_s": [0.04, 0.05], "update_cpu_s": [0.03, 0.03], "loop_cpu_s": 0.1}
    ]
    site = [
        run(10, 1, [1.0, 1.0])
        | {"update_s": [0.05, 0.06], "update_cpu_s": [0.03, 0.045], "loop_cpu_s": 0.08}
    ]
    row = summarize("pi05", False, lt, site, 1e-5)
    assert row["lerobot_update_ms_median"] == pytest.approx(45.0)
    assert row["site_update_cpu_ms_median"] == pytest.approx(37.5)
    assert (row["lerobot_cpu_steps_per_s"], row["site_cpu_steps_per_s"]) == (20.0, 25.0)
    line = format_update([row]).splitlines()[2]
    assert (
        "45.0, 55.0, 1.222" in line
        and "30.0, 37.5, 1.250" in line
        and "20.00, 25.00, 1.250" in line
    )
