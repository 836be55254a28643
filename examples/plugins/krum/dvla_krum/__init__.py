"""Krum and Multi-Krum (Blanchard et al., NeurIPS 2017) as a decent-vla strategy plugin.

The light half: the YAML section's model and the spec the ``dvla.strategies`` entry point
names. Sites load it to validate the experiment; only the server imports ``strategy``.

    fl:
      strategy: {name: krum, num_malicious: 1, num_selected: 1}
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dvla.common.config import PluginConfig
from dvla.common.plugins import StrategyPlugin


class KrumConfig(PluginConfig):
    """Krum keeps the update closest to its n - f - 2 nearest others; Multi-Krum
    (num_selected > 1) averages the num_selected best, weighted by their samples."""

    name: Literal["krum"] = "krum"
    # f: the Byzantine sites tolerated (Krum's guarantee needs n > 2f + 2).
    num_malicious: int = Field(0, ge=0)
    # m: updates kept (1: Krum; more: Multi-Krum). More than the round has keeps all.
    num_selected: int = Field(1, ge=1)
    # Server learning rate applied to the selected mean.
    server_lr: float = Field(1.0, gt=0)


def _label(cfg: KrumConfig) -> str:
    kind = "krum" if cfg.num_selected == 1 else f"multi-krum m={cfg.num_selected}"
    return f"{kind} f={cfg.num_malicious}"


KRUM = StrategyPlugin(
    KrumConfig, server="dvla_krum.strategy:build", label=_label, single_updates=True
)
