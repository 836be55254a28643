"""SO-101 site calibrations for the synthetic sites (client/so101.py): the per-joint
``offset + scale * true`` reading of each site, its camera shift, and the YAML/JSON file
``decent-vla make-dataset --shape so101 --calibration`` reads.

A real arm's calibration (``lerobot-calibrate``) maps motor ticks to degrees with its own
zero and range; two arms of one model then read the same pose as different angles. An
offset and a scale per joint is the first-order form of that difference, enough to give
the sites the distribution shift the paper measures (Fig. calib).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SO101_JOINTS = (
    "shoulder_pan",
    "shoulder_lift",
    "elbow_flex",
    "wrist_flex",
    "wrist_roll",
    "gripper",
)


# site -> joint -> (offset in the joint's units, scale). wrist_roll: a and b 101.8 degrees
# apart, the paper's Fig. calib; the others are small shifts of the size the figure shows.
DEFAULT_CALIBRATION: dict[str, dict[str, tuple[float, float]]] = {
    "site-a": {"wrist_roll": (-50.9, 1.0), "wrist_flex": (0.0, 1.0), "shoulder_pan": (0.0, 1.0)},
    "site-b": {"wrist_roll": (50.9, 1.0), "wrist_flex": (6.0, 1.0), "shoulder_pan": (-3.0, 1.0)},
    "site-c": {"wrist_roll": (12.0, 1.0), "wrist_flex": (-4.0, 1.0), "shoulder_pan": (5.0, 1.0)},
}
# site -> (dx, dy) pixels the scene moves in the overhead view (camera placement).
DEFAULT_CAMERA_SHIFT: dict[str, tuple[int, int]] = {
    "site-a": (0, 0),
    "site-b": (3, -2),
    "site-c": (-2, 3),
}


@dataclass(frozen=True)
class SiteCalibration:
    """One site's per-joint reading: ``offset + scale * true`` (degrees, gripper 0..100)."""

    offset: tuple[float, ...]
    scale: tuple[float, ...]

    @classmethod
    def identity(cls) -> SiteCalibration:
        return cls((0.0,) * len(SO101_JOINTS), (1.0,) * len(SO101_JOINTS))

    def apply(self, true: np.ndarray) -> np.ndarray:
        return (np.asarray(self.offset) + np.asarray(self.scale) * true).astype(np.float32)


def parse_calibration(
    calibration: Mapping[str, Mapping[str, Any]] | None, sites: Sequence[str]
) -> dict[str, SiteCalibration]:
    """Validated per-site calibrations; a joint or site not named reads true (0, 1).

    A joint's value is a pair ``(offset, scale)`` or a mapping ``{offset, scale}``
    (the YAML form); a scale must be positive (a mirrored motor is a recalibration, not
    a scale) and both finite.
    """
    out = {s: SiteCalibration.identity() for s in sites}
    for site, joints in (calibration or {}).items():
        if site not in out:
            raise ValueError(f"calibration names site {site!r}; the sites are {list(sites)}")
        if not isinstance(joints, Mapping):
            raise ValueError(f"calibration.{site}: expected joint -> {{offset, scale}} mapping")
        offset, scale = list(out[site].offset), list(out[site].scale)
        for joint, value in joints.items():
            if joint not in SO101_JOINTS:
                raise ValueError(
                    f"calibration.{site}: unknown joint {joint!r}; valid: {', '.join(SO101_JOINTS)}"
                )
            off, sc = _offset_scale(f"calibration.{site}.{joint}", value)
            i = SO101_JOINTS.index(joint)
            offset[i], scale[i] = off, sc
        out[site] = SiteCalibration(tuple(offset), tuple(scale))
    return out


def _offset_scale(where: str, value: Any) -> tuple[float, float]:
    if isinstance(value, Mapping):
        unknown = set(value) - {"offset", "scale"}
        if unknown:
            raise ValueError(f"{where}: unknown keys {sorted(unknown)}; valid: offset, scale")
        off, sc = value.get("offset", 0.0), value.get("scale", 1.0)
    elif isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2:
        off, sc = value
    else:
        raise ValueError(f"{where}: expected {{offset, scale}} or [offset, scale], got {value!r}")
    ok = all(isinstance(x, int | float) and not isinstance(x, bool) for x in (off, sc))
    if not ok or not (math.isfinite(off) and math.isfinite(sc)) or sc <= 0:
        raise ValueError(
            f"{where}: offset and scale must be finite numbers and scale > 0; got {off!r}, {sc!r}"
        )
    return float(off), float(sc)


def parse_camera_shift(
    shift: Mapping[str, Any] | None, sites: Sequence[str]
) -> dict[str, tuple[int, int]]:
    out = {s: (0, 0) for s in sites}
    for site, value in (shift or {}).items():
        if site not in out:
            raise ValueError(f"camera_shift names site {site!r}; the sites are {list(sites)}")
        ok = isinstance(value, Sequence) and not isinstance(value, str) and len(value) == 2
        if not ok or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise ValueError(f"camera_shift.{site}: expected [dx, dy] in pixels, got {value!r}")
        out[site] = (int(value[0]), int(value[1]))
    return out


def load_calibration_file(
    path: Path,
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """(calibration, camera_shift) from a YAML or JSON file (JSON is YAML).

    The file maps site -> joint -> {offset, scale}, and optionally site -> camera_shift
    -> [dx, dy]::

        site-a:
          wrist_roll: {offset: -50.9, scale: 1.0}
          camera_shift: [0, 0]

    The values are checked by make_synthetic_so101 against the split's sites; here only
    the shape of the file, so that its errors name the file.
    """
    import yaml

    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ValueError(f"{path}: cannot read the calibration file: {err}") from err
    if not isinstance(doc, Mapping) or not doc:
        raise ValueError(f"{path}: expected site -> joint -> {{offset, scale}}, got {doc!r}")
    calibration: dict[str, dict[str, Any]] = {}
    shift: dict[str, Any] = {}
    for site, joints in doc.items():
        if not isinstance(joints, Mapping):
            raise ValueError(f"{path}: {site}: expected joint -> {{offset, scale}}")
        joints = dict(joints)
        if "camera_shift" in joints:
            shift[str(site)] = joints.pop("camera_shift")
        calibration[str(site)] = joints
    return calibration, shift
