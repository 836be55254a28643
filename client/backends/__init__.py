"""Policy backends, one file each, and the one builder that maps config to backend.

Which backend a name means is the plugin registry's (common/plugins.py): a policy plugin
names its builder ``module:callable``, imported only when a site builds it, so the numpy
backend and the daemon start without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from dvla.client.backend import PolicyBackend
from dvla.common import plugins
from dvla.common.config import ExperimentConfig
from dvla.common.plugins import PluginError, resolve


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
    spec = plugins.registry().get("policy", exp.backend.name).spec
    backend = resolve(spec.build)(exp, site_id=site_id, data=data, state_dir=state_dir)
    if not isinstance(backend, PolicyBackend):
        raise PluginError(
            f"policy plugin {exp.backend.name!r} built a {type(backend).__name__}, which is "
            "not a PolicyBackend (client/backend.py)"
        )
    site_part = plugins.registry().get("strategy", exp.fl.strategy.name).spec.site
    if site_part is not None:  # the strategy's site half wraps the policy (SCAFFOLD)
        backend = resolve(site_part)(exp.fl.strategy, backend, site_id=site_id, state_dir=state_dir)
        if not isinstance(backend, PolicyBackend):
            raise PluginError(
                f"strategy plugin {exp.fl.strategy.name!r}'s site part built a "
                f"{type(backend).__name__}, which is not a PolicyBackend (client/backend.py)"
            )
    return backend
