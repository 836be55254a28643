"""Site data: a synthetic LIBERO-like LeRobotDataset, the episode table, and shards.

The synthetic dataset exists so that every real code path (LeRobotDataset writing and
reading, lerobot's statistics, processors and policies) runs offline in seconds. It mirrors
what lerobot's LIBERO env and the hub dataset ``HuggingFaceVLA/libero`` give a policy:
fps 10, two cameras ``observation.images.image`` / ``image2``, an 8-d state and 7-d
actions in [-1, 1], one language instruction per episode.

Actions are a smooth function of time and task (a task-specific phase and frequency per
dimension) and the images show a task-coloured square that moves with the state, so a
policy can learn something measurable from a few hundred frames.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.client.hub import hub_access, lerobot_dataset_cache, offline_dataset_root
from dvla.common.partition import EpisodeInfo

log = structlog.get_logger("dvla.dataset")

FPS = 10
STATE_DIM = 8
ACTION_DIM = 7
CAMERA_KEYS = ("observation.images.image", "observation.images.image2")

# LIBERO-style instructions; task i of the synthetic data uses entry i modulo the list.
TASK_INSTRUCTIONS = (
    "put the red bowl on the plate",
    "open the top drawer of the cabinet",
    "pick up the alphabet soup and place it in the basket",
    "turn on the stove",
    "put the black bowl on the wooden cabinet",
    "push the plate to the front of the stove",
    "put the cream cheese in the bowl",
    "close the microwave",
)


def synthetic_features(image_size: int) -> dict[str, dict[str, Any]]:
    """The feature spec of the synthetic dataset (LeRobotDataset.create's ``features``)."""
    image = {
        "dtype": "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channels"],
    }
    return {
        CAMERA_KEYS[0]: dict(image),
        CAMERA_KEYS[1]: dict(image),
        "observation.state": {
            "dtype": "float32",
            "shape": (STATE_DIM,),
            "names": [f"s{i}" for i in range(STATE_DIM)],
        },
        "action": {
            "dtype": "float32",
            "shape": (ACTION_DIM,),
            "names": [f"a{i}" for i in range(ACTION_DIM)],
        },
    }


def _task_colour(task: int) -> np.ndarray:
    rng = np.random.default_rng(1000 + task)
    return rng.integers(64, 256, size=3, dtype=np.uint8)


def _episode_arrays(
    task: int, episode_seed: int, frames: int, size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Actions, states and the two camera streams of one episode (deterministic)."""
    rng = np.random.default_rng(episode_seed)
    t = np.arange(frames, dtype=np.float32) / FPS
    dims = np.arange(ACTION_DIM, dtype=np.float32)
    # Each task has its own frequency/phase per dimension; episodes add a small offset so
    # that episodes of one task are similar but not identical.
    freq = 0.5 + 0.15 * ((task * 3 + dims) % 5)
    phase = 0.7 * task + 0.4 * dims + rng.normal(0, 0.1, ACTION_DIM)
    actions = 0.8 * np.sin(2 * np.pi * freq * t[:, None] / 2 + phase)
    actions[:, -1] = np.where(t < t[-1] / 2, -1.0, 1.0) * (1 if task % 2 else -1)  # gripper
    actions = np.clip(actions, -1, 1).astype(np.float32)
    state = np.zeros((frames, STATE_DIM), np.float32)
    state[:, : ACTION_DIM - 1] = np.cumsum(actions[:, : ACTION_DIM - 1], axis=0) / FPS
    state[:, ACTION_DIM - 1] = actions[:, -1]
    state[:, ACTION_DIM] = -actions[:, -1]  # LIBERO's state has two gripper fingers
    images = np.zeros((2, frames, size, size, 3), np.uint8)
    colour = _task_colour(task)
    side = max(2, size // 6)
    images[1, :, :, :] = (colour // 4)[None, None, None, :]  # 2nd camera: task-tinted scene
    for f in range(frames):
        cx = int((0.5 + 0.35 * np.tanh(state[f, 0])) * (size - side))
        cy = int((0.5 + 0.35 * np.tanh(state[f, 1])) * (size - side))
        images[0, f, cy : cy + side, cx : cx + side] = colour
        gx = int((0.5 + 0.4 * actions[f, 2]) * (size - side))
        images[1, f, size // 2 : size // 2 + side, gx : gx + side] = 255
    return actions, state, images[0], images[1]


@functools.cache
def video_backend() -> str:
    """lerobot's video decoder for this machine, chosen once and logged in one line.

    Left to itself, lerobot (``get_safe_default_video_backend``) imports torchcodec for
    every dataset it opens and, where torchcodec's FFmpeg libraries are absent, logs a
    warning holding one traceback per FFmpeg version it tried, then falls back to PyAV
    (which works: FACTS.md, "Installing"). Passing the backend explicitly skips that probe;
    the fallback is recorded here once, at info level, with the libraries that were
    missing, and the full loader text at debug.
    """
    if importlib.util.find_spec("torchcodec") is None:
        log.info("dataset.video_backend", backend="pyav", reason="torchcodec is not installed")
        return "pyav"
    try:
        importlib.import_module("torchcodec")
    except (ImportError, OSError, RuntimeError) as err:
        text = str(err)
        missing = sorted(set(re.findall(r"(\S+\.so[.\d]*): cannot open shared object", text)))
        log.info(
            "dataset.video_backend",
            backend="pyav",
            reason="torchcodec cannot load (no FFmpeg 4-8 libraries)" if missing else text[:200],
            missing=missing,
        )
        log.debug("dataset.torchcodec_load_error", error=text)
        return "pyav"
    return "torchcodec"


def add_episode(
    ds: Any,
    arrays: tuple[np.ndarray, ...],
    instruction: str,
    camera_keys: tuple[str, str] = CAMERA_KEYS,
) -> None:
    """One episode of (actions, states, camera 0, camera 1) frames into ``ds``, saved."""
    actions, state, cam0, cam1 = arrays
    for f in range(len(actions)):
        ds.add_frame(
            {
                camera_keys[0]: cam0[f],
                camera_keys[1]: cam1[f],
                "observation.state": state[f],
                "action": actions[f],
                "task": instruction,
            }
        )
    ds.save_episode()


def make_synthetic_libero(
    out_dir: Path,
    *,
    num_tasks: int = 4,
    episodes_per_task: int = 3,
    frames_per_episode: int = 20,
    image_size: int = 64,
    seed: int = 0,
    repo_id: str = "dvla/synthetic-libero",
    on_episode: Callable[[int, int], None] | None = None,
) -> Path:
    """Write a LIBERO-like LeRobotDataset at ``out_dir`` (which must not exist) offline.

    Episodes are ordered task by task (episode e has task e // episodes_per_task).
    ``on_episode(saved, total)`` is called after each saved episode (progress).
    Returns the dataset root.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if num_tasks < 1 or episodes_per_task < 1 or frames_per_episode < 2:
        raise ValueError(
            f"need num_tasks >= 1, episodes_per_task >= 1 and "
            f"frames_per_episode >= 2; got {num_tasks}, {episodes_per_task}, "
            f"{frames_per_episode}"
        )
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(
            f"{out_dir} exists; make_synthetic_libero writes a new dataset "
            "into a directory that does not exist yet"
        )
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=synthetic_features(image_size),
        root=out_dir,
        robot_type="panda",
        use_videos=False,
        video_backend=video_backend(),
    )
    for task in range(num_tasks):
        instruction = TASK_INSTRUCTIONS[task % len(TASK_INSTRUCTIONS)]
        if task >= len(TASK_INSTRUCTIONS):
            instruction = f"{instruction} (variant {task // len(TASK_INSTRUCTIONS)})"
        for ep in range(episodes_per_task):
            arrays = _episode_arrays(
                task, seed * 100_003 + task * 1_009 + ep, frames_per_episode, image_size
            )
            add_episode(ds, arrays, instruction)
            if on_episode is not None:
                on_episode(task * episodes_per_task + ep + 1, num_tasks * episodes_per_task)
    ds.finalize()
    return out_dir


# ------------------------------------------------------------------------- reading
def resolve_source(source: str, root: str | None) -> tuple[str, str | None]:
    """(repo_id, root) for lerobot: an existing local directory is its own root."""
    if root is None and Path(source).is_dir():
        return f"local/{Path(source).name}", str(Path(source))
    if root is None:
        cached = offline_dataset_root(source)
        if cached is not None:
            return source, str(cached)
    return source, root


# What a dataset that cannot be loaded names as the setting to change.
_SET_DATA = "set data.repo_id (or dvla-client --data) to a LeRobotDataset directory or hub id"


def load_metadata(source: str, root: str | None = None):  # -> LeRobotDatasetMetadata
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    repo_id, root = resolve_source(source, root)
    with hub_access("the dataset", source, _SET_DATA, lerobot_dataset_cache()[0]):
        return LeRobotDatasetMetadata(repo_id, root=root)


def readable_metadata(repo_id: str | None, root: str | None = None):  # -> metadata | None
    """The dataset's metadata when it is readable here (on disk or in the hub cache), else
    None: an export or a dry run on a machine without the data keeps the checkpoint's
    features and statistics."""
    if repo_id is None:
        return None
    try:
        return load_metadata(repo_id, root)
    except (OSError, ValueError) as err:  # not on disk and no hub
        log.warning("dataset.unreadable", source=repo_id, error=str(err)[:300])
        return None


def episode_table(source: str, root: str | None = None) -> tuple[list[str], list[EpisodeInfo]]:
    """Task strings (by task index) and one EpisodeInfo per episode, for partitioning."""
    meta = load_metadata(source, root)
    task_frame = meta.tasks  # pandas frame indexed by the task string, column task_index
    tasks_by_index = {
        int(i): str(t) for t, i in zip(task_frame.index, task_frame["task_index"], strict=True)
    }
    tasks = [tasks_by_index[i] for i in range(len(tasks_by_index))]
    index_of = {t: i for i, t in tasks_by_index.items()}
    episodes = []
    for ep in meta.episodes:
        ep_tasks = tuple(sorted(index_of[str(t)] for t in ep["tasks"]))
        episodes.append(
            EpisodeInfo(
                index=int(ep["episode_index"]), tasks=ep_tasks, num_frames=int(ep["length"])
            )
        )
    episodes.sort(key=lambda e: e.index)
    return tasks, episodes


def load_shard(
    source: str,
    root: str | None = None,
    episodes: Sequence[int] | None = None,
    delta_timestamps: dict[str, list[float]] | None = None,
    image_transforms: Any = None,
):  # -> LeRobotDataset
    """A LeRobotDataset over ``episodes`` of ``source`` (None: every episode)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    repo_id, root = resolve_source(source, root)
    eps = None if episodes is None else sorted(int(e) for e in episodes)
    if eps is not None and not eps:
        raise ValueError(
            f"the shard of {source} has no episodes; pass None for all episodes "
            "or a non-empty list of episode indices"
        )
    with hub_access("the dataset", source, _SET_DATA, lerobot_dataset_cache()[0]):
        return LeRobotDataset(
            repo_id,
            root=root,
            episodes=eps,
            delta_timestamps=delta_timestamps,
            image_transforms=image_transforms,
            video_backend=video_backend(),
        )


# ------------------------------------------------------------------ statistics
# lerobot's bookkeeping columns: counters, not features a normalizer reads.
_INDEX_KEYS = frozenset({"timestamp", "frame_index", "episode_index", "index", "task_index"})
_VISUAL_DTYPES = frozenset({"image", "video"})


def dataset_stats(meta: Any) -> dict[str, dict[str, np.ndarray]]:
    """The statistics lerobot recorded with the dataset (meta/stats.json), its features
    only: the normalizer a site builds with (lerobot_build)."""
    return {
        k: {n: np.asarray(v) for n, v in st.items()}
        for k, st in (meta.stats or {}).items()
        if k not in _INDEX_KEYS
    }


def shard_feature_stats(dataset: Any):  # -> featstats.SiteStats
    """The statistics of a loaded shard's features that the site sends the server
    (``common/featstats.py``): exact moments and per-dimension quantile sketches of each
    numeric vector feature (state, action) over the shard's own frames, read from its
    table (no image is decoded); each camera's moments from the dataset's
    ``meta/stats.json``, as lerobot computed them when the data was recorded."""
    from dvla.common import featstats

    meta = dataset.meta
    table = dataset.hf_dataset.data  # the shard's rows only (lerobot filters episodes)
    out: dict[str, Any] = {}
    for key, spec in meta.features.items():
        dtype, shape = str(spec.get("dtype")), tuple(int(d) for d in spec.get("shape", ()))
        names = spec.get("names")
        names = list(names) if isinstance(names, list) and len(names) == math.prod(shape) else None
        if dtype in _VISUAL_DTYPES:
            st = (meta.stats or {}).get(key)
            if st is None or not {"mean", "std", "min", "max", "count"} <= set(st):
                continue  # no recorded moments: the normalizer keeps the checkpoint's
            out[key] = featstats.from_moments(
                int(np.asarray(st["count"]).ravel()[0]),
                st["mean"],
                st["std"],
                st["min"],
                st["max"],
                dtype=dtype,
                shape=shape,
                # The axes' names (height, width, channels): how lerobot reads the shape.
                names=list(spec["names"]) if len(spec.get("names") or ()) == len(shape) else None,
            )
        elif key not in _INDEX_KEYS and dtype.startswith("float") and len(shape) == 1:
            col = table.column(key).combine_chunks()
            values = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), -1)
            out[key] = featstats.summarize(values, dtype=dtype, shape=shape, names=names)
    return out
