"""``decent-vla heterogeneity RUN``: per-joint W1 between sites from the statistics the
server stored, the most divergent table, the figures, and its refusals (exit 2)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import structlog
from structlog.testing import LogCapture

from dvla.common import featstats as fs
from dvla.experiment import heterogeneity
from dvla.experiment.cli import main
from dvla.experiment.report import PNG_MAGIC

JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
# Calibration offsets from site-a, in degrees: site-b's wrist_roll sits 100 away.
OFFSETS = {
    "site-a": np.zeros(6),
    "site-b": np.array([4.0, -2.0, 1.0, 5.0, 100.0, 0.0]),
    "site-c": np.array([-3.0, 1.0, 0.0, 12.0, 30.0, 2.0]),
}


def _frames(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack(
        [
            rng.normal(0, 20, n),
            rng.uniform(-60, 40, n),
            rng.normal(10, 5, n),
            rng.normal(-20, 8, n),
            rng.normal(-50, 6, n),
            rng.uniform(0, 100, n),
        ]
    )


def _write_site(sites: Path, site: str, stats: fs.SiteStats) -> None:
    sites.mkdir(parents=True, exist_ok=True)
    (sites / f"{site}.stats").write_bytes(fs.encode(stats))


@pytest.fixture
def run(tmp_path: Path) -> Path:
    """A run directory whose server stored three SO-101 sites' statistics (5000 frames
    each: past k, so the sketches approximate)."""
    rng = np.random.default_rng(0)
    sites = tmp_path / "run" / "server" / "stats" / "sites"
    for site, offset in OFFSETS.items():
        frames = _frames(rng, 5000)
        action = frames + offset
        # The state's offsets half the action's: the action leads the table by 50 degrees.
        state = frames + offset / 2 + rng.normal(0, 1, frames.shape)
        _write_site(
            sites,
            site,
            {
                "action": fs.summarize(action, names=JOINTS),
                "observation.state": fs.summarize(state, names=JOINTS),
            },
        )
    return tmp_path / "run"


def test_heterogeneity_names_the_offset_joint_first(
    run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["heterogeneity", str(run), "--top", "4"]) == 0
    printed = capsys.readouterr().out
    report = run / "report"
    md = (report / "heterogeneity.md").read_text()
    first_row = md.split("## Most divergent")[1].strip().splitlines()[2]
    cells = [c.strip() for c in first_row.strip("|").split("|")]
    assert cells[:3] == ["action", "wrist_roll", "site-a / site-b"]
    assert first_row in printed and str(report / "heterogeneity.md") in printed

    doc = json.loads((report / "heterogeneity.json").read_text())
    assert doc["sites"] == ["site-a", "site-b", "site-c"]
    assert list(doc["features"]) == ["action", "observation.state"]
    assert len(doc["top"]) == 4
    assert (doc["top"][0]["feature"], doc["top"][0]["dim"]) == ("action", "wrist_roll")
    # Its W1 is what featstats computes from the stored bytes, within its bound of 100.
    sites = run / "server" / "stats" / "sites"
    a, b = (fs.decode((sites / f"{s}.stats").read_bytes())["action"] for s in ("site-a", "site-b"))
    pair = doc["features"]["action"]["pairs"][0]
    assert (pair["a"], pair["b"]) == ("site-a", "site-b")
    assert pair["w1"] == fs.wasserstein(a, b).tolist()
    assert pair["bound"] == fs.wasserstein_error_bound(a, b).tolist()
    assert abs(pair["w1"][4] - 100.0) <= pair["bound"][4] < 5.0
    assert doc["top"][0]["w1"] == pair["w1"][4]
    assert doc["top"][0]["mean_b"] - doc["top"][0]["mean_a"] == pytest.approx(100.0, abs=0.5)

    for name in ("heterogeneity_action.png", "heterogeneity_observation_state.png"):
        data = (report / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000


def test_a_server_state_directory_and_out(
    run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The module's own logger, captured whatever an earlier test configured structlog to
    # (a cached logger filtering at warning ignores capture_logs).
    cap = LogCapture()
    logger = structlog.wrap_logger(
        None, processors=[cap], wrapper_class=structlog.make_filtering_bound_logger(0)
    )
    monkeypatch.setattr(heterogeneity, "log", logger)
    rep = heterogeneity.build_heterogeneity(run / "server", tmp_path / "elsewhere", top=2)
    logs = cap.entries
    assert [f.name for f in rep.files] == [
        "heterogeneity.md",
        "heterogeneity.json",
        "heterogeneity_action.png",
        "heterogeneity_observation_state.png",
    ]
    assert all(f.parent == tmp_path / "elsewhere" and f.exists() for f in rep.files)
    done = [e for e in logs if e["event"] == "heterogeneity.done"]
    assert len(done) == 1 and done[0]["sites"] == ["site-a", "site-b", "site-c"]


def _no_files(run: Path) -> None:
    for f in (run / "server" / "stats" / "sites").iterdir():
        f.unlink()


def _one_site(run: Path) -> None:
    for s in ("site-b", "site-c"):
        (run / "server" / "stats" / "sites" / f"{s}.stats").unlink()


def _corrupt(run: Path) -> None:
    f = run / "server" / "stats" / "sites" / "site-b.stats"
    f.write_bytes(f.read_bytes()[:-50])


def _seven_joints(run: Path) -> None:
    rng = np.random.default_rng(1)
    _write_site(
        run / "server" / "stats" / "sites",
        "site-c",
        {"action": fs.summarize(rng.normal(size=(300, 7)))},
    )


def _no_stats_dir(run: Path) -> None:
    for f in (run / "server" / "stats" / "sites").iterdir():
        f.unlink()
    (run / "server" / "stats" / "sites").rmdir()


@pytest.mark.parametrize(
    ("breakage", "message"),
    [
        (_no_stats_dir, "no site statistics under"),
        (_no_files, "holds no <site-id>.stats file"),
        (_one_site, "only site-a sent statistics"),
        (_corrupt, "site-b.stats: feature statistics refused: .*truncated"),
        (_seven_joints, "'action' has different shapes across sites"),
    ],
    ids=["no stats dir", "no files", "one site", "corrupt file", "mismatching shapes"],
)
def test_unusable_statistics_exit_2_saying_why(
    run: Path,
    capsys: pytest.CaptureFixture[str],
    breakage,
    message: str,  # type: ignore[no-untyped-def]
) -> None:
    breakage(run)
    assert main(["heterogeneity", str(run)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("decent-vla heterogeneity: ")
    assert re.search(message, err), err
    assert not (run / "report" / "heterogeneity.md").exists()


def test_synthetic_so101_sites_recover_the_papers_wrist_roll_gap(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The SO-101 sites' generator (client/so101.py): every site's true wrist moves are
    alike, so its recorded W1 between sites a and b is their calibration offsets' gap,
    101.8 degrees, and wrist_flex's is 6."""
    from dvla.client import so101

    calib = so101.parse_calibration(so101.DEFAULT_CALIBRATION, list(so101.DEFAULT_CALIBRATION))
    sites = tmp_path / "state" / "stats" / "sites"
    for site, tasks in so101.site_tasks("color_pairs").items():
        true = np.concatenate(
            [
                so101.true_trajectory(task, episode_seed=100 * t + e, habit_seed=e, frames=150)
                for t, task in enumerate(tasks)
                for e in range(12)
            ]
        )  # 3600 frames: past k
        rec = calib[site].apply(true)
        _write_site(sites, site, {"action": fs.summarize(rec, names=list(so101.JOINT_NAMES))})
    assert main(["heterogeneity", str(tmp_path / "state"), "--top", "3"]) == 0
    doc = json.loads((tmp_path / "state" / "report" / "heterogeneity.json").read_text())
    top = doc["top"][0]
    assert (top["dim"], top["a"], top["b"]) == ("wrist_roll.pos", "site-a", "site-b")
    assert abs(top["w1"] - 101.8) <= top["bound"] < 2.5
    ab = doc["features"]["action"]["pairs"][0]
    flex = so101.JOINT_NAMES.index("wrist_flex.pos")
    assert abs(ab["w1"][flex] - 6.0) <= ab["bound"][flex]
    assert "wrist_roll.pos" in capsys.readouterr().out
