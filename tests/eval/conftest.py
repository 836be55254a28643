"""LIBERO evaluation tests: a tiny real policy in the real LIBERO simulator, offline.

They skip, with LIBERO's own reason, where the ``libero`` extra is not installed.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("torch")
pytest.importorskip("lerobot")


@pytest.fixture(scope="session")
def libero_ready() -> None:
    from dvla.eval.libero_setup import libero_available, prepare_libero

    why = libero_available()
    if why is not None:
        pytest.skip(f"LIBERO cannot run here: {why}")
    prepare_libero()


@pytest.fixture(scope="session")
def eval_assets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    import torch

    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("eval-assets")
    data = make_synthetic_libero(
        root / "data", num_tasks=4, episodes_per_task=2, frames_per_episode=12
    )
    return {"data": data, "smolvla": build_tiny_policy("smolvla", root / "smolvla", data)}
