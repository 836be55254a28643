"""Policy backends, one file each, and the one builder that maps config to backend.

Heavy imports (torch, lerobot) happen only inside the branch that needs them, so the
numpy backend and the daemon start without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dvla.client.backend import PolicyBackend
from dvla.common.config import ExperimentConfig, LerobotBackendConfig, NumpyBackendConfig


@dataclass(frozen=True)
class SiteData:
    """What data this site trains on."""

    # Hub repo id or local LeRobotDataset path (None: the experiment's data.repo_id).
    source: str | None
    # Episode indices of the site's shard (None: every episode of the source).
    episodes: list[int] | None = None
    # Held-out episodes for the offline validation metric.
    val_episodes: list[int] | None = None


def build_backend(
    exp: ExperimentConfig, *, site_id: str, data: SiteData, state_dir: Path
) -> PolicyBackend:
    cfg = exp.backend
    if isinstance(cfg, NumpyBackendConfig):
        from dvla.client.backends.numpy_backend import NumpyBackend

        return NumpyBackend(cfg, site_id=site_id)
    if isinstance(cfg, LerobotBackendConfig):
        from dvla.client.backends.lerobot_backend import build_lerobot_backend

        return build_lerobot_backend(exp, site_id=site_id, data=data, state_dir=state_dir)
    raise ValueError(f"unknown backend {cfg!r}; valid: lerobot, numpy")
