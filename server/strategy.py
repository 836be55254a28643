"""The Strategy contract: how the server folds a round's updates into the float32 master.

Every strategy of the paper and of Reddi et al.'s family is coordinate-wise, so the server
applies it block by block over the flat scope: memory stays one master + the strategy's own
state + a few block buffers, whatever the number of sites. A strategy sees, per block, the
master slice, its state slices and the round's updates for that block (the weighted mean,
or every site's values for robust aggregators).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dvla.common.round_config import ConfigValue


@runtime_checkable
class BlockUpdates(Protocol):
    """The round's updates restricted to one block of the flat scope."""

    # Normalised aggregation weights, one per site, in site-id order.
    weights: np.ndarray
    # The block's elements [start, stop) of the flat scope, and the scope's length: a
    # strategy whose scope has parts of its own (SCAFFOLD's control variates, appended
    # to the model's) finds them by offset.
    start: int
    stop: int
    scope_numel: int

    def mean(self) -> np.ndarray:
        """Weighted mean delta over the block, float32."""
        ...

    def stack(self) -> np.ndarray:
        """Every site's delta over the block, float32, shape (sites, block)."""
        ...


@dataclass(frozen=True)
class StrategyContext:
    """What a strategy's builder may know of the experiment beyond its own section."""

    # data.partitioning.num_clients: the N of SCAFFOLD's |S| / N.
    num_sites: int = 1


@runtime_checkable
class Strategy(Protocol):
    name: str
    # Names of the float32 state buffers, each the size of the master (checkpointed).
    state_names: tuple[str, ...]

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        """The sites' configuration for round ``round``'s local training, like Flower's
        ``configure_fit``: keys of ``common/round_config.SITE_CONFIG_KEYS``. Most
        strategies ask nothing ({}); FedProx asks for its proximal term."""
        ...

    def begin_round(self, round: int) -> None:
        """Called once per round before the first block."""
        ...

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        """Update ``master`` (and ``state``) in place for one block."""
        ...

    def scalar_state(self) -> dict[str, Any]:
        """JSON-able scalars (e.g. the step count) for the checkpoint."""
        ...

    def load_scalar_state(self, state: dict[str, Any]) -> None: ...


class StrategyDefaults:
    """The members most strategies leave as they are, to inherit: no state buffers, no
    scalars, nothing asked of the sites, nothing to do when a round begins."""

    state_names: tuple[str, ...] = ()

    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return {}

    def begin_round(self, round: int) -> None:
        return None

    def scalar_state(self) -> dict[str, Any]:
        return {}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        return None


@runtime_checkable
class SurveyingStrategy(Strategy, Protocol):
    """A strategy that must see the whole round before it folds any block (Krum scores
    each update by its distance to the others over the whole scope).

    ``aggregate`` then makes two passes over the spools: ``survey`` sees every block once
    (the same blocks, in the same order, as ``apply`` will), then ``apply`` sees them
    again. Memory stays a few block buffers; what the strategy keeps from the survey is
    its own (a sites x sites matrix for Krum)."""

    def survey(self, updates: BlockUpdates) -> None:
        """Called for every block, in order, after ``begin_round`` and before any apply."""
        ...
