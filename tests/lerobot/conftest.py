"""Session fixtures: one synthetic LIBERO-like dataset and tiny real policies, built once.

Everything is offline (HF_HUB_OFFLINE=1) and single-threaded: the suite runs on 2 shared
cores, where torch's default thread count makes step times swing widely.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")


@pytest.fixture(scope="session", autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def lerobot_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("lerobot")


@pytest.fixture(scope="session")
def synthetic_dataset(lerobot_root: Path) -> Path:
    from dvla.client.dataset import make_synthetic_libero

    return make_synthetic_libero(
        lerobot_root / "synthetic-libero",
        num_tasks=4,
        episodes_per_task=3,
        frames_per_episode=20,
        image_size=64,
    )


class TinyPolicies:
    """Builds each tiny policy the first time a test asks for it."""

    def __init__(self, root: Path, dataset: Path) -> None:
        self.root, self.dataset, self._built = root, dataset, {}

    def __call__(self, policy: str) -> Path:
        if policy not in self._built:
            from dvla.tiny import build_tiny_policy

            self._built[policy] = build_tiny_policy(
                policy, self.root / f"tiny-{policy}", self.dataset
            )
        return self._built[policy]


@pytest.fixture(scope="session")
def tiny_policies(lerobot_root: Path, synthetic_dataset: Path) -> TinyPolicies:
    return TinyPolicies(lerobot_root, synthetic_dataset)
