"""``decent-vla make-dataset``: synthetic LeRobotDatasets, LIBERO-like or SO-101 sites.

Two shapes share the command: ``libero`` (one dataset, the default as before) and
``so101`` (one dataset per site plus the pooled one, client/so101.py). A flag that only
one shape reads is refused with the other, so that ``--tasks 6 --shape so101`` does not
silently write the paper's fixed six tasks while the user believes they chose them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dvla.common import exitcodes

SHAPES = ("libero", "so101")
# flag -> the one shape that reads it; the others (episodes, frames, size, seed) are shared.
_SHAPE_ONLY = {"tasks": "libero", "split": "so101", "calibration": "so101"}
_DEFAULTS: dict[str, dict[str, int | None]] = {
    "libero": {"episodes_per_task": 3, "frames": 20, "image_size": 64},
    "so101": {"episodes_per_task": 2, "frames": 30, "image_size": None},
}


def add_make_dataset_parser(sub: argparse._SubParsersAction) -> None:
    md = sub.add_parser(
        "make-dataset",
        help="write a synthetic LeRobotDataset (LIBERO-like, or SO-101 sites)",
    )
    md.add_argument("out", help="output directory (must not exist)")
    md.add_argument("--shape", choices=SHAPES, default="libero", help="default libero")
    md.add_argument("--tasks", type=int, help="libero: number of tasks (default 4)")
    md.add_argument("--episodes-per-task", type=int, help="default libero 3, so101 2")
    md.add_argument("--frames", type=int, help="frames per episode (default libero 20, so101 30)")
    md.add_argument("--image-size", type=int, help="square images (default libero 64; so101 48x64)")
    md.add_argument("--seed", type=int, default=0)
    md.add_argument(
        "--split",
        choices=("tasks", "color_pairs"),
        help="so101: 2 sites x 3 tasks, or 3 sites x both orders of a colour pair (default)",
    )
    md.add_argument(
        "--calibration",
        help="so101: YAML/JSON site -> joint -> {offset, scale} (and camera_shift: [dx, dy]); "
        "default: wrist_roll of site-a and site-b 101.8 degrees apart",
    )


def make_dataset_command(args: argparse.Namespace) -> int:
    """Write the dataset(s) and print their paths (one per line, ``site: path`` for so101).

    Raises ValueError for a flag of the other shape or a bad calibration file (main
    prints it and exits with the usage code).
    """
    wrong = [
        f
        for f, shape in _SHAPE_ONLY.items()
        if getattr(args, f) is not None and shape != args.shape
    ]
    if wrong:
        flags = ", ".join(f"--{f.replace('_', '-')} ({_SHAPE_ONLY[f]} only)" for f in wrong)
        raise ValueError(f"--shape {args.shape} does not take {flags}")
    given = {k: getattr(args, k) for k in _DEFAULTS[args.shape] if getattr(args, k) is not None}
    opts = {**_DEFAULTS[args.shape], **given}
    if args.shape == "libero":
        from dvla.client.dataset import make_synthetic_libero

        path = make_synthetic_libero(
            Path(args.out),
            num_tasks=4 if args.tasks is None else args.tasks,
            episodes_per_task=opts["episodes_per_task"],
            frames_per_episode=opts["frames"],
            image_size=opts["image_size"],
            seed=args.seed,
        )
        print(path)
        return exitcodes.OK
    from dvla.client.so101 import make_synthetic_so101
    from dvla.client.so101_calibration import load_calibration_file

    calibration = shift = None
    if args.calibration is not None:
        calibration, shift = load_calibration_file(Path(args.calibration))
    kwargs = {} if opts["image_size"] is None else {"image_size": opts["image_size"]}
    paths = make_synthetic_so101(
        Path(args.out),
        split=args.split or "color_pairs",
        episodes_per_task=opts["episodes_per_task"],
        frames_per_episode=opts["frames"],
        seed=args.seed,
        calibration=calibration,
        camera_shift=shift or None,  # a file without camera_shift keeps the default views
        **kwargs,
    )
    for name, path in paths.items():
        print(f"{name}: {path}")
    return exitcodes.OK
