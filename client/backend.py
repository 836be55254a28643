"""The PolicyBackend contract: what the site daemon needs from a local trainer.

A backend owns the site's policy, its optimizer and its data shard. The daemon never sees
torch: scope tensors cross this boundary as float32 numpy arrays keyed by the manifest's
names. Implementations live in ``backends/`` (one file each) and are built from the
experiment's ``backend`` section by ``backends.build_backend``.

The daemon moves the scope through the block methods (``read_scope``, ``write_scope``,
``scope_received``, ``read_delta``): a block is a range of one tensor's flattened
elements, at most one stream chunk long, so the daemon holds a few chunks of the scope
and never a copy of it (issue 15: whole-scope copies cost the site 18 bytes/param and
OOM-killed it at 1 B parameters). ``get_scope``/``set_scope`` and ``TrainResult.delta``
are whole-tensor conveniences for tests and tools.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from dvla.common.round_config import ConfigValue, check_round_config
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import Manifest


@dataclass(frozen=True)
class TrainPlan:
    round: int
    local_steps: int
    # The strategy's configuration of this round (common/round_config.py), checked when
    # the plan is made: a key this version does not know is refused, not ignored.
    config: Mapping[str, ConfigValue] = field(default_factory=dict)
    # A strategy's site part may ask for a control-variate correction (SCAFFOLD): after
    # each optimizer step, every scope tensor moves by -lr * correction[name], lr being
    # that step's learning rate (NVFlare's PTScaffoldHelper.model_update). Only given to
    # a backend with ``supports_step_correction``; float32, the tensors' shapes.
    step_correction: Mapping[str, np.ndarray] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "config", check_round_config(self.config))

    @property
    def proximal_mu(self) -> float:
        """FedProx mu (0: no proximal term). Only sent to a backend with supports_proximal."""
        return float(self.config.get("proximal_mu", 0.0))


@dataclass
class TrainResult:
    # delta = local - global over the scope, float32, keyed by manifest name, for tests
    # and tools (it may be computed lazily, tensor by tensor, or be None). The daemon reads
    # the delta through PolicyBackend.read_delta instead, block by block, and casts it to
    # bfloat16 for the wire (the difference is taken in float32 first).
    delta: Mapping[str, np.ndarray] | None
    # The site's FedAvg weight n_k: frames of its training shard (paper Sec. III), and
    # its episodes (the weight with data.weighting: episodes).
    num_samples: int
    num_episodes: int = 0
    metrics: dict[str, float] = field(default_factory=dict)
    # The sum of the learning rates of the round's steps (the K * lr of SCAFFOLD's
    # option II); None from a backend that does not report it.
    lr_sum: float | None = None


@runtime_checkable
class PolicyBackend(Protocol):
    """One site's local trainer over one federated scope."""

    # e.g. "numpy", "lerobot/smolvla"
    name: str
    # The backend adds mu/2 ||theta - theta_global||^2 to its local loss when asked.
    supports_proximal: bool
    # Optional (absent: False): the backend applies TrainPlan.step_correction after each
    # optimizer step and reports TrainResult.lr_sum.
    # Optional (absent: no statistics): feature_stats() -> bytes, the training shard's
    # statistics (common/featstats.encode) sent at registration; and
    # set_normalizer(stats, source), which swaps in the pooled normalizer a round's plan
    # carries (lerobot's {feature: {stat: array}}, data.normalization pooled).

    def manifest(self) -> Manifest:
        """The federated scope: names, shapes and site dtypes, in stream order."""
        ...

    def get_scope(self) -> dict[str, np.ndarray]:
        """Current scope values as float32 arrays (the initial global before round 1)."""
        ...

    def set_scope(self, values: dict[str, np.ndarray]) -> None:
        """Load the global scope received from the server (float32 arrays).

        The arrays are views of a buffer the daemon reuses next round: copy what you keep.
        """
        ...

    def read_scope(self, name: str, start: int, stop: int) -> np.ndarray:
        """Float32 elements ``start:stop`` of scope tensor ``name``, flattened (the initial
        global before round 1). A view or a copy: the daemon is done with it before its
        next call."""
        ...

    def write_scope(self, name: str, start: int, values: np.ndarray) -> None:
        """Set elements ``start:start + values.size`` of tensor ``name`` (flattened) from
        the global being received (float32; a buffer the daemon reuses: copy it). A
        backend may also offer ``write_scope_bf16(name, start, bits)``, the same elements
        from their bfloat16 bits (uint16): the daemon then hands it the wire's bits and
        the backend widens them where its tensors live, in one pass."""
        ...

    def scope_received(self) -> None:
        """Every element of this round's global has been written; train starts from it."""
        ...

    def train(self, plan: TrainPlan) -> TrainResult:
        """Run plan.local_steps optimizer steps from the scope last set; return the delta."""
        ...

    def read_delta(self, name: str, start: int, stop: int) -> np.ndarray:
        """Float32 ``local - global`` elements ``start:stop`` of tensor ``name``
        (flattened) after ``train``; a view or a copy, as for read_scope. A backend may
        also offer ``read_delta_bf16(name, start, stop, out)``, the same block rounded to
        bfloat16 bits (nearest even) into a uint16 ``out``; the daemon then uses it."""
        ...

    def num_train_samples(self) -> int:
        """Frames in the site's training shard."""
        ...

    def shard(self) -> ShardDeclaration:
        """The training shard as loaded: declared at registration, checked by the server."""
        ...

    def save_personal(self, directory: Path) -> None:
        """Persist what stays at the site (parameters outside the scope, optimizer state)."""
        ...

    def load_personal(self, directory: Path) -> bool:
        """Restore what save_personal wrote; False when there is nothing to restore."""
        ...
