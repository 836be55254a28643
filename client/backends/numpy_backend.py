"""A deterministic numpy 'policy' for protocol tests and transport benchmarks.

Not a robot policy and not the product: each local step moves the parameters a fraction
``lr`` of the way towards a per-site target, so the delta is a known function of the
global scope, the site id and the number of steps.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dvla.client.backend import TrainPlan, TrainResult
from dvla.common.config import ExperimentConfig, NumpyBackendConfig
from dvla.common.numpy_scope import initial_scope, tensor_name
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import Manifest, TensorSpec, bf16_bits_to_f32

NUM_EPISODES = 10  # notional: the weight under data.weighting: episodes


def _site_seed(seed: int, site_id: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}:{site_id}".encode()).digest()[:8], "little")


def site_targets(cfg: NumpyBackendConfig, site_id: str) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(_site_seed(cfg.seed, site_id))
    return {
        tensor_name(i): rng.standard_normal(shape, dtype=np.float32)
        for i, shape in enumerate(cfg.shapes)
    }


def local_update(
    values: dict[str, np.ndarray],
    targets: dict[str, np.ndarray],
    lr: float,
    steps: int,
    proximal_mu: float = 0.0,
    correction: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """``steps`` gradient steps on 1/2||x - target||^2 (+ mu/2 ||x - x0||^2), in float32;
    with ``correction`` each step also moves by -lr * correction (SCAFFOLD)."""
    out = {}
    for name, x0 in values.items():
        x = x0.astype(np.float32, copy=True)
        t = targets[name]
        for _ in range(steps):
            grad = (x - t) + np.float32(proximal_mu) * (x - x0)
            x -= np.float32(lr) * grad
            if correction is not None:
                x -= np.float32(lr) * correction[name]
        out[name] = x
    return out


class NumpyBackend:
    name = "numpy"
    supports_proximal = True
    supports_step_correction = True

    def __init__(self, cfg: NumpyBackendConfig, *, site_id: str) -> None:
        self.cfg = cfg
        self.site_id = site_id
        self._values = initial_scope(cfg)
        self._targets = site_targets(cfg, site_id)
        self._local: dict[str, np.ndarray] = {}  # after train: the trained scope
        self._manifest = Manifest.of(
            TensorSpec(n, tuple(a.shape), "float32") for n, a in self._values.items()
        )

    def manifest(self) -> Manifest:
        return self._manifest

    def get_scope(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._values.items()}

    def set_scope(self, values: dict[str, np.ndarray]) -> None:
        self._values = {k: np.asarray(values[k], dtype=np.float32).copy() for k in self._values}

    def read_scope(self, name: str, start: int, stop: int) -> np.ndarray:
        return self._values[name].reshape(-1)[start:stop]

    def write_scope(self, name: str, start: int, values: np.ndarray) -> None:
        flat = self._values[name].reshape(-1)  # a view: the arrays are this backend's own
        flat[start : start + values.size] = values

    def write_scope_bf16(self, name: str, start: int, bits: np.ndarray) -> None:
        flat = self._values[name].reshape(-1)
        bf16_bits_to_f32(bits, out=flat[start : start + bits.size])

    def scope_received(self) -> None:
        self._local = {}

    def read_delta(self, name: str, start: int, stop: int) -> np.ndarray:
        # Element-wise, so block by block equals the whole-tensor delta train returns.
        return (
            self._local[name].reshape(-1)[start:stop] - self._values[name].reshape(-1)[start:stop]
        )

    def num_train_samples(self) -> int:
        return 100 + (_site_seed(self.cfg.seed, self.site_id) % 100)

    def shard(self) -> ShardDeclaration:
        """No dataset: NUM_EPISODES notional episodes of num_train_samples() frames."""
        return ShardDeclaration.of(range(NUM_EPISODES), self.num_train_samples())

    def train(self, plan: TrainPlan) -> TrainResult:
        t0 = time.perf_counter()
        if self.cfg.step_time_s:
            time.sleep(self.cfg.step_time_s * plan.local_steps)  # simulated compute
        local = local_update(
            self._values,
            self._targets,
            self.cfg.lr,
            plan.local_steps,
            plan.proximal_mu,
            plan.step_correction,
        )
        self._local = local
        delta = {k: local[k] - self._values[k] for k in local}
        loss = float(sum(0.5 * np.sum((local[k] - self._targets[k]) ** 2) for k in local))
        dt = max(time.perf_counter() - t0, 1e-9)
        return TrainResult(
            delta=delta,
            num_samples=self.num_train_samples(),
            num_episodes=NUM_EPISODES,
            metrics={"train_loss": loss, "steps_per_s": plan.local_steps / dt},
            lr_sum=self.cfg.lr * plan.local_steps,
        )

    def save_personal(self, directory: Path) -> None:  # nothing stays personal
        return None

    def load_personal(self, directory: Path) -> bool:
        return False


def build(exp: ExperimentConfig, *, site_id: str, data: object, state_dir: Path) -> NumpyBackend:
    """The policy plugin's builder (common/builtin_plugins.py): no data, no state."""
    if not isinstance(exp.backend, NumpyBackendConfig):
        raise TypeError(f"backend {exp.backend.name!r} is not the numpy backend")
    return NumpyBackend(exp.backend, site_id=site_id)
