"""Deterministic client partitions of a dataset's episodes (owned by the partition work)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class EpisodeInfo:
    index: int  # episode index in the dataset
    tasks: tuple[int, ...]  # task indices of the episode (LIBERO: exactly one)
    num_frames: int
