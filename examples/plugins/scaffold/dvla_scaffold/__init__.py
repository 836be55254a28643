"""SCAFFOLD (Karimireddy et al., ICML 2020, option II) as a decent-vla strategy plugin.

The control variates travel as part of the federated scope: the strategy appends one
float32 tensor per scope tensor (``scaffold.c.<name>``, starting at zero), so the server's
c is broadcast with the model and each site's c_i delta is uploaded with its model delta,
through the same chunked bf16 streams, spools and checkpoints. The server half
(``server``) folds the two halves of the scope with their own rules; the site half
(``site``) wraps the site's policy backend, corrects every local step by c - c_i and
keeps c_i in the site's state directory.

    fl:
      strategy: {name: scaffold}
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dvla.common.config import PluginConfig
from dvla.common.plugins import StrategyPlugin
from dvla.common.tensors import Manifest, TensorSpec

PREFIX = "scaffold.c."


class ScaffoldConfig(PluginConfig):
    name: Literal["scaffold"] = "scaffold"
    # The server learning rate on the model's mean delta (eta_g of the paper).
    server_lr: float = Field(1.0, gt=0)


def control_scope(model: Manifest) -> Manifest:
    """The policy's scope followed by one control variate per tensor, same shape."""
    controls = [TensorSpec(PREFIX + t.name, t.shape, "float32") for t in model.tensors]
    return Manifest.of([*model.tensors, *controls])


def _label(cfg: ScaffoldConfig) -> str:
    return "scaffold" if cfg.server_lr == 1.0 else f"scaffold lr={cfg.server_lr:g}"


SCAFFOLD = StrategyPlugin(
    ScaffoldConfig,
    server="dvla_scaffold.server:build",
    site="dvla_scaffold.site:wrap",
    scope=control_scope,
    label=_label,
)
