"""Synthetic SO-101 sites: one LeRobotDataset per site, shaped as ``lerobot-record`` writes.

The paper's real-robot study (Sec. Q5) runs six cube-stacking tasks ("put the {X} cube on
top of the {Y} cube", ordered colour pairs) on SO-101 arms at two or three sites, each task
collected at the site that owns it. No arm is reachable here, so tests and demos use these
datasets instead: every code path that a lab's ``lerobot-record`` data takes (features,
statistics, normalization, the rename map to pi0.5's cameras) runs on them offline.

What they share with a real SO-101 follower recording (lerobot 0.6.1,
``robots/so_follower``): 6-d ``observation.state`` and ``action`` named ``<joint>.pos``,
body joints in degrees (``use_degrees=True``, lerobot's default), the gripper in 0..100
(``MotorNormMode.RANGE_0_100``), fps 30, one task string per episode, and
``robot_type="so_follower"``: 0.6.1's ``SO101Follower`` is an alias of ``SOFollower`` whose
``name`` is ``so_follower``, and lerobot-record writes ``robot_type=robot.name`` (older
lerobot releases wrote ``so101_follower``). Cameras are an overhead and a wrist view as the
paper's sites have; they are small ``image`` features here where lerobot-record writes
480x640 ``video``, which changes no statistic the federation pools.

Calibration heterogeneity is the point. Every site records the same physical task family
(one "true" joint trajectory per task and episode seed); a site's reading of joint j is
``offset_j + scale_j * true_j``, applied to state and action alike (leader and follower are
calibrated together at a site). With equal scales, two sites' distributions of a joint
differ by exactly the offset difference, so the Wasserstein distance between them equals
it: the heterogeneity tooling is tested against that known answer. The default calibration
puts ``wrist_roll`` of sites a and b 101.8 degrees apart on opposite sides of zero (the
paper's measure) and shifts ``wrist_flex`` and ``shoulder_pan`` a little across sites.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvla.client.dataset import add_episode, video_backend
from dvla.client.so101_calibration import (
    DEFAULT_CALIBRATION,
    DEFAULT_CAMERA_SHIFT,
    SO101_JOINTS,
    SiteCalibration,
    parse_calibration,
    parse_camera_shift,
)

JOINT_NAMES = tuple(f"{j}.pos" for j in SO101_JOINTS)  # lerobot's motor feature names
FPS = 30  # lerobot-record's usual --dataset.fps for an SO-101 at 30 fps cameras
ROBOT_TYPE = "so_follower"
CAMERA_KEYS = ("observation.images.overhead", "observation.images.wrist")

# The paper names no cube colours; three give its six ordered pairs.
COLOURS = ("red", "green", "blue")
_RGB = {"red": (220, 40, 40), "green": (40, 180, 60), "blue": (40, 80, 220)}
# Where each colour's cube sits, as the shoulder_pan angle (degrees) that reaches it.
_PAN_DEG = {"red": -30.0, "green": 0.0, "blue": 30.0}

SPLITS = ("tasks", "color_pairs")
POOLED = "pooled"


def task_text(top: str, bottom: str) -> str:
    """The paper's instruction for one ordered colour pair."""
    return f"put the {top} cube on top of the {bottom} cube"


# The six tasks, ordered: (red, green), (red, blue), (green, red), (green, blue), ...
TASKS: tuple[tuple[str, str], ...] = tuple((a, b) for a in COLOURS for b in COLOURS if a != b)


def site_tasks(split: str, sites: Sequence[str] | None = None) -> dict[str, list[tuple[str, str]]]:
    """Which tasks each site owns (and collects): the paper's two experiments.

    ``tasks``: two sites, three tasks each (the paper does not say which three; here the
    first three and the last three of TASKS). ``color_pairs``: three sites, both stacking
    orders of one colour pair each.
    """
    if split == "tasks":
        owned = [list(TASKS[:3]), list(TASKS[3:])]
    elif split == "color_pairs":
        pairs = [(a, b) for i, a in enumerate(COLOURS) for b in COLOURS[i + 1 :]]
        owned = [[(a, b), (b, a)] for a, b in pairs]
    else:
        raise ValueError(f"unknown SO-101 split {split!r}; valid: {', '.join(SPLITS)}")
    names = list(sites) if sites is not None else default_sites(split)
    # "pooled" is the centralized reference's directory beside the sites'.
    bad = len(set(names)) != len(names) or not all(names) or POOLED in names
    if len(names) != len(owned) or bad:
        raise ValueError(
            f"split {split!r} has {len(owned)} sites; got {names!r} "
            f"(give {len(owned)} distinct non-empty site ids other than {POOLED!r})"
        )
    return dict(zip(names, owned, strict=True))


def default_sites(split: str) -> list[str]:
    n = 2 if split == "tasks" else 3
    return [f"site-{chr(ord('a') + i)}" for i in range(n)]


def _smooth(x: np.ndarray) -> np.ndarray:
    """0 -> 1 on [0, 1] with zero slope at both ends (a demonstrator's move)."""
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def true_trajectory(
    task: tuple[str, str], episode_seed: int, habit_seed: int, frames: int
) -> np.ndarray:
    """The physical joint trajectory (frames x 6) of one stacking demonstration.

    Reach the top cube, close the gripper, carry it over the bottom cube, lower and
    release, each phase a smooth move; cube positions jitter per episode (a few degrees),
    so episodes of one task are alike but not equal. Only shoulder_pan depends on the
    task; the other joints' moves are the same for every task and the wrist's roll is
    the operator's habit (``habit_seed``, the episode's number within its task). So two
    sites with as many tasks and episodes each have identical true distributions of
    every joint but shoulder_pan, and their recorded ones differ by the calibration
    alone: the Wasserstein distance of wrist_roll or wrist_flex between them is exactly
    the offset difference (with equal scales).
    """
    rng = np.random.default_rng(episode_seed)
    habit = np.random.default_rng(habit_seed)
    top, bottom = task
    u = np.linspace(0.0, 1.0, frames)
    pan_top = _PAN_DEG[top] + rng.normal(0, 2.0)
    pan_bottom = _PAN_DEG[bottom] + rng.normal(0, 2.0)
    reach, carry = _smooth(u / 0.35), _smooth((u - 0.45) / 0.35)
    dip = np.exp(-(((u - 0.40) / 0.08) ** 2)) + np.exp(-(((u - 0.85) / 0.08) ** 2))
    q = np.empty((frames, len(SO101_JOINTS)), np.float64)
    q[:, 0] = pan_top * reach + (pan_bottom - pan_top) * carry
    q[:, 1] = -20.0 + 35.0 * reach - 10.0 * carry + 12.0 * dip
    q[:, 2] = 60.0 - 30.0 * reach + 10.0 * carry - 8.0 * dip
    q[:, 3] = 40.0 + 15.0 * dip - 10.0 * reach
    q[:, 4] = habit.normal(0, 3.0) + 8.0 * np.sin(2 * np.pi * (u + habit.uniform(0, 0.2)))
    closed = _smooth((u - 0.38) / 0.06) - _smooth((u - 0.88) / 0.06)
    q[:, 5] = 60.0 - 55.0 * closed
    return q


def _images(
    true: np.ndarray, task: tuple[str, str], size: tuple[int, int], shift: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Overhead and wrist views that move with the physical (uncalibrated) arm."""
    h, w = size
    frames = len(true)
    side = max(2, min(h, w) // 8)
    overhead = np.full((frames, h, w, 3), 90, np.uint8)
    wrist = np.zeros((frames, h, w, 3), np.uint8)
    dx, dy = shift

    def col(pan: float) -> int:
        return int(np.clip((0.5 + pan / 90.0) * (w - side) + dx, 0, w - side))

    row = int(np.clip(h // 3 + dy, 0, h - side))
    for c in COLOURS:  # the three cubes, fixed in the scene
        overhead[:, row : row + side, col(_PAN_DEG[c]) : col(_PAN_DEG[c]) + side] = _RGB[c]
    for f in range(frames):
        gx = col(true[f, 0])
        gy = int(np.clip((h - side) * (0.9 - true[f, 1] / 80.0) + dy, 0, h - side))
        overhead[f, gy : gy + side, gx : gx + side] = 255  # the gripper from above
        # Wrist view: the top cube's colour fills more of the frame as the gripper closes.
        fill = int((1.0 - true[f, 5] / 60.0) * (h - 1)) + 1
        wrist[f, h - fill :, :] = _RGB[task[0]]
        wrist[f, : h - fill, :] = np.array(_RGB[task[1]], np.uint8) // 3
    return overhead, wrist


def so101_features(image_size: tuple[int, int]) -> dict[str, dict[str, Any]]:
    """lerobot-record's feature spec for an SO-101 follower with two cameras."""
    image = {"dtype": "image", "shape": (*image_size, 3), "names": ["height", "width", "channels"]}
    joint = {"dtype": "float32", "shape": (len(SO101_JOINTS),), "names": list(JOINT_NAMES)}
    return {
        CAMERA_KEYS[0]: dict(image),
        CAMERA_KEYS[1]: dict(image),
        "observation.state": dict(joint),
        "action": dict(joint),
    }


@dataclass(frozen=True)
class _Episode:
    site: str
    task: tuple[str, str]
    seed: int
    habit_seed: int


def _site_episodes(
    owned: Mapping[str, list[tuple[str, str]]], episodes_per_task: int, seed: int
) -> dict[str, list[_Episode]]:
    out: dict[str, list[_Episode]] = {}
    for site, tasks in owned.items():
        eps = []
        for task in tasks:
            t = TASKS.index(task)
            eps += [
                _Episode(site, task, seed * 100_003 + t * 1_009 + e, seed * 100_003 + 77_777 + e)
                for e in range(episodes_per_task)
            ]
        out[site] = eps
    return out


def _write(
    out_dir: Path,
    repo_id: str,
    episodes: list[_Episode],
    frames: int,
    size: tuple[int, int],
    calib: Mapping[str, SiteCalibration],
    shift: Mapping[str, tuple[int, int]],
    tick: Callable[[], None],
) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=so101_features(size),
        root=out_dir,
        robot_type=ROBOT_TYPE,
        use_videos=False,
        video_backend=video_backend(),
    )
    for ep in episodes:
        true = true_trajectory(ep.task, ep.seed, ep.habit_seed, frames + 1)
        # The leader's position is the action; the follower reaches it one frame later.
        action = calib[ep.site].apply(true[1:])
        state = calib[ep.site].apply(true[:-1])
        overhead, wrist = _images(true[:-1], ep.task, size, shift[ep.site])
        add_episode(ds, (action, state, overhead, wrist), task_text(*ep.task), CAMERA_KEYS)
        tick()
    ds.finalize()
    return out_dir


def make_synthetic_so101(
    out_root: Path,
    *,
    split: str = "color_pairs",
    episodes_per_task: int = 2,
    frames_per_episode: int = 30,
    image_size: int | tuple[int, int] = (48, 64),
    seed: int = 0,
    calibration: Mapping[str, Mapping[str, Any]] | None = None,
    camera_shift: Mapping[str, Any] | None = None,
    sites: Sequence[str] | None = None,
    pooled: bool = True,
    on_episode: Callable[[int, int], None] | None = None,
) -> dict[str, Path]:
    """One SO-101 LeRobotDataset per site under ``out_root/<site>``, offline.

    ``calibration``: site -> joint -> (offset, scale) or {offset, scale}; None takes
    DEFAULT_CALIBRATION (for the sites it names). ``camera_shift``: site -> (dx, dy)
    pixels; None takes DEFAULT_CAMERA_SHIFT. ``pooled``: also write ``out_root/pooled``,
    the union of every site's episodes under their own calibrations (the centralized
    reference's data). ``out_root`` must not exist. Returns {site: path, ..., "pooled":
    path}. ``on_episode(saved, total)`` reports progress over every dataset written.
    """
    owned = site_tasks(split, sites)
    names = list(owned)
    if episodes_per_task < 1 or frames_per_episode < 2:
        raise ValueError(
            "need episodes_per_task >= 1 and frames_per_episode >= 2; got "
            f"{episodes_per_task}, {frames_per_episode}"
        )
    size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    if len(size) != 2 or min(size) < 8:
        raise ValueError(
            f"image_size must be >= 8 pixels (int or (height, width)); got {image_size!r}"
        )
    if calibration is None:
        calibration = {s: DEFAULT_CALIBRATION[s] for s in names if s in DEFAULT_CALIBRATION}
    if camera_shift is None:
        camera_shift = {s: DEFAULT_CAMERA_SHIFT[s] for s in names if s in DEFAULT_CAMERA_SHIFT}
    calib = parse_calibration(calibration, names)
    shift = parse_camera_shift(camera_shift, names)
    out_root = Path(out_root)
    if out_root.exists():
        raise FileExistsError(
            f"{out_root} exists; make_synthetic_so101 writes new datasets into a directory "
            "that does not exist yet"
        )
    per_site = _site_episodes(owned, episodes_per_task, seed)
    total = sum(len(e) for e in per_site.values()) * (2 if pooled else 1)
    saved = [0]

    def tick() -> None:
        saved[0] += 1
        if on_episode is not None:
            on_episode(saved[0], total)

    size2 = (int(size[0]), int(size[1]))
    args = (frames_per_episode, size2, calib, shift, tick)
    paths = {
        s: _write(out_root / s, f"dvla/synthetic-so101-{s}", eps, *args)
        for s, eps in per_site.items()
    }
    if pooled:
        union = [e for s in names for e in per_site[s]]
        paths[POOLED] = _write(out_root / POOLED, f"dvla/synthetic-so101-{POOLED}", union, *args)
    return paths
