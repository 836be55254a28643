"""The site half of SCAFFOLD: the policy backend, wrapped.

The wrapper shows the daemon the scope [x ; c] (``control_scope``): it hands the model's
tensors to the policy backend and keeps the control variates itself. Training runs the
backend with the step correction c - c_i (``TrainPlan.step_correction``: after each
optimizer step y <- y - lr (c - c_i)), then option II of the paper:

    c_i+ = c_i - c + (x - y_i) / (sum of the round's step learning rates)

and the upload's c half is dc_i = c_i+ - c_i. c_i is site state: written atomically to
STATE/scaffold/c_i.safetensors when the backend's own personal state is (right after
training, before the delta is spooled), and read back bit for bit when the site starts.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from safetensors.numpy import load, save

from dvla.client.backend import PolicyBackend, TrainPlan, TrainResult
from dvla.common.atomic import write_bytes_atomic
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import Manifest, bf16_bits_to_f32, f32_to_bf16_bits
from dvla_scaffold import PREFIX, ScaffoldConfig, control_scope

STATE_FILE = Path("scaffold") / "c_i.safetensors"


class ScaffoldSite:
    """A PolicyBackend over [x ; c] around the site's own backend."""

    supports_step_correction = False  # the correction is this wrapper's own

    def __init__(self, inner: PolicyBackend, state_dir: Path) -> None:
        if not getattr(inner, "supports_step_correction", False):
            raise ValueError(
                f"fl.strategy scaffold needs a backend that applies a step correction; "
                f"backend {inner.name!r} does not (lerobot and numpy do)"
            )
        self.inner = inner
        self.name = f"{inner.name}+scaffold"
        self.supports_proximal = inner.supports_proximal
        self._manifest = control_scope(inner.manifest())
        shapes = {t.name: t.shape for t in inner.manifest().tensors}
        self._c = {n: np.zeros(s, np.float32) for n, s in shapes.items()}  # the server's
        self._ci = {n: np.zeros(s, np.float32) for n, s in shapes.items()}  # this site's
        self._dc: dict[str, np.ndarray] = {}  # after train: dc_i, the upload's c half
        self._next: dict[str, np.ndarray] | None = None  # c_i+, kept once personal is
        self._path = state_dir / STATE_FILE
        self._load()

    # ------------------------------------------------------------------ state
    def _load(self) -> None:
        if self._path.exists():
            stored = load(self._path.read_bytes())
            if set(stored) != set(self._ci) or any(
                stored[n].shape != self._ci[n].shape for n in stored
            ):
                raise ValueError(f"{self._path} holds another scope's control variates")
            self._ci = {n: stored[n].astype(np.float32) for n in self._ci}

    def save_personal(self, directory: Path) -> None:
        self.inner.save_personal(directory)
        if self._next is not None:
            self._ci, self._next = self._next, None
        meta = {"tensors": json.dumps(sorted(self._ci))}
        write_bytes_atomic(self._path, save(self._ci, metadata=meta))

    def load_personal(self, directory: Path) -> bool:
        self._load()
        return self.inner.load_personal(directory)

    def control_variates(self) -> dict[str, np.ndarray]:
        """This site's c_i (tests, tools)."""
        return {n: a.copy() for n, a in self._ci.items()}

    # ------------------------------------------------------------------ the scope
    @staticmethod
    def _control(name: str) -> str | None:
        return name[len(PREFIX) :] if name.startswith(PREFIX) else None

    def manifest(self) -> Manifest:
        return self._manifest

    def get_scope(self) -> dict[str, np.ndarray]:
        return self.inner.get_scope() | {PREFIX + n: a.copy() for n, a in self._c.items()}

    def set_scope(self, values: dict[str, np.ndarray]) -> None:
        self.inner.set_scope({n: values[n] for n in self._c})
        self._c = {n: np.asarray(values[PREFIX + n], np.float32).copy() for n in self._c}

    def read_scope(self, name: str, start: int, stop: int) -> np.ndarray:
        c = self._control(name)
        if c is None:
            return self.inner.read_scope(name, start, stop)
        return self._c[c].reshape(-1)[start:stop]

    def write_scope(self, name: str, start: int, values: np.ndarray) -> None:
        c = self._control(name)
        if c is None:
            self.inner.write_scope(name, start, values)
        else:
            self._c[c].reshape(-1)[start : start + values.size] = values

    def write_scope_bf16(self, name: str, start: int, bits: np.ndarray) -> None:
        c = self._control(name)
        widen = getattr(self.inner, "write_scope_bf16", None)
        if c is not None:
            bf16_bits_to_f32(bits, out=self._c[c].reshape(-1)[start : start + bits.size])
        elif widen is not None:
            widen(name, start, bits)
        else:
            self.inner.write_scope(name, start, bf16_bits_to_f32(bits))

    def scope_received(self) -> None:
        self.inner.scope_received()

    # ------------------------------------------------------------------ training
    def train(self, plan: TrainPlan) -> TrainResult:
        correction = {n: self._c[n] - self._ci[n] for n in self._c}
        result = self.inner.train(dataclasses.replace(plan, step_correction=correction))
        if not result.lr_sum or result.lr_sum <= 0:
            raise ValueError(f"backend {self.inner.name!r} reported no learning rates")
        scale = np.float32(1.0 / result.lr_sum)
        self._dc, nxt = {}, {}
        for name, shape in ((t.name, t.shape) for t in self.inner.manifest().tensors):
            delta = self.inner.read_delta(name, 0, int(np.prod(shape, dtype=np.int64)))
            # c_i+ - c_i = -c + (x - y_i) / lr_sum, with y_i - x the model's delta.
            dc = (-self._c[name].reshape(-1) - delta * scale).reshape(shape)
            self._dc[name] = dc.astype(np.float32)
            nxt[name] = self._ci[name] + self._dc[name]
        self._next = nxt
        return dataclasses.replace(result, delta=None)

    def read_delta(self, name: str, start: int, stop: int) -> np.ndarray:
        c = self._control(name)
        if c is None:
            return self.inner.read_delta(name, start, stop)
        return self._dc[c].reshape(-1)[start:stop]

    def read_delta_bf16(self, name: str, start: int, stop: int, out: np.ndarray) -> None:
        cast = getattr(self.inner, "read_delta_bf16", None)
        if self._control(name) is None and cast is not None:
            cast(name, start, stop, out)
        else:
            f32_to_bf16_bits(self.read_delta(name, start, stop), out=out)

    # ------------------------------------------------------------------ the rest
    def num_train_samples(self) -> int:
        return self.inner.num_train_samples()

    def shard(self) -> ShardDeclaration:
        return self.inner.shard()


def wrap(
    cfg: ScaffoldConfig, backend: PolicyBackend, *, site_id: str, state_dir: Path
) -> ScaffoldSite:
    return ScaffoldSite(backend, state_dir)
