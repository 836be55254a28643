"""A transport-bench site: the real SiteDaemon with a backend that trains instantly.

Its "training" returns a fixed small random delta, so the figures the bench prints are
those of the wire, the codec and the aggregation, not of a model. It holds what a real
site's backend would and no more (issue 15): its "model", the float32 scope, lives in a
file mapped into memory in the site's state dir (np.memmap, so the kernel may page it
out where two sites and a server do not fit in RAM together, as at 3.35 B parameters),
and its delta is one small pattern repeated, cast chunk by chunk by the daemon.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import grpc
import numpy as np
from prometheus_client import CollectorRegistry

from dvla.client.backend import TrainPlan, TrainResult
from dvla.client.main import fetch_experiment, redial_for
from dvla.client.metrics import ClientMetrics
from dvla.client.site import SiteDaemon
from dvla.client.transport import GrpcTransport
from dvla.common.config import NumpyBackendConfig
from dvla.common.logs import configure_logging
from dvla.common.memory import tune_malloc
from dvla.common.numpy_scope import initial_blocks, scope_manifest
from dvla.common.shard import ShardDeclaration
from dvla.common.tensors import Manifest, bf16_bits_to_f32
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS

# Elements of the delta pattern (16 MB): longer than a chunk (2 Mi bf16 elements at
# 4 MiB), so no chunk repeats itself and each compresses like a real delta's.
PATTERN = 1 << 22


class InstantBackend:
    name = "bench"
    supports_proximal = True

    def __init__(
        self, cfg: NumpyBackendConfig, site_id: str, state_dir: Path, model: str = "file"
    ) -> None:
        self._m: Manifest = scope_manifest(cfg)
        self._pos = {spec.name: start for spec, start, _ in self._m.offsets()}
        state_dir.mkdir(parents=True, exist_ok=True)
        # The experiment's own initial weights (the server checks their digest), drawn
        # into the mapped file one block at a time as the server draws them.
        n = max(1, self._m.numel)
        self._model = (
            np.memmap(state_dir / "bench-model.f32", np.float32, "w+", shape=(n,))
            if model == "file"
            else np.empty(n, dtype=np.float32)  # anonymous memory, as a torch model's
        )
        pos = 0
        for block in initial_blocks(cfg):
            self._model[pos : pos + block.size] = block
            pos += block.size
        seed = int.from_bytes(hashlib.sha256(site_id.encode()).digest()[:4], "little")
        rng = np.random.default_rng(seed)
        # A delta the size of one small AdamW step: bf16 of it compresses like a real one.
        self._pattern = rng.standard_normal(PATTERN, dtype=np.float32) * np.float32(1e-4)

    def manifest(self) -> Manifest:
        return self._m

    def _flat(self, name: str, start: int, stop: int) -> np.ndarray:
        at = self._pos[name]
        return self._model[at + start : at + stop]

    def read_scope(self, name: str, start: int, stop: int) -> np.ndarray:
        return self._flat(name, start, stop)

    def write_scope(self, name: str, start: int, values: np.ndarray) -> None:
        self._flat(name, start, start + values.size)[:] = values

    def write_scope_bf16(self, name: str, start: int, bits: np.ndarray) -> None:
        bf16_bits_to_f32(bits, out=self._flat(name, start, start + bits.size))

    def scope_received(self) -> None:
        return None

    def read_delta(self, name: str, start: int, stop: int) -> np.ndarray:
        a = (self._pos[name] + start) % PATTERN
        n = stop - start
        if a + n <= PATTERN:
            return self._pattern[a : a + n]
        return np.concatenate([self._pattern[a:], self._pattern[: a + n - PATTERN]])

    def get_scope(self) -> dict[str, np.ndarray]:
        return {
            s.name: np.array(self._flat(s.name, 0, s.numel)).reshape(s.shape)
            for s in self._m.tensors
        }

    def set_scope(self, values: dict[str, np.ndarray]) -> None:
        for s in self._m.tensors:
            self.write_scope(s.name, 0, np.asarray(values[s.name], np.float32).reshape(-1))

    def num_train_samples(self) -> int:
        return 1000

    def shard(self) -> ShardDeclaration:
        return ShardDeclaration.of(range(10), self.num_train_samples())

    def train(self, plan: TrainPlan) -> TrainResult:
        return TrainResult(None, 1000, 10, {"train_loss": 1.0})

    def save_personal(self, directory: Path) -> None:
        return None

    def load_personal(self, directory: Path) -> bool:
        return False


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--server", required=True)
    p.add_argument("--site-id", required=True)
    p.add_argument("--state-dir", required=True)
    p.add_argument(
        "--model",
        choices=["file", "memory"],
        default="file",
        help="the backend's model: a mapped file in the state dir, or anonymous memory",
    )
    a = p.parse_args()
    configure_logging("info", json_logs=True)
    tune_malloc()

    def dial(options: list[tuple[str, int]]) -> grpc.Channel:
        return grpc.insecure_channel(a.server, options=options)

    transport = GrpcTransport(dial(CLIENT_CHANNEL_OPTIONS))
    exp = fetch_experiment(transport, a.site_id, 120)
    transport = redial_for(exp, transport, dial)
    if not isinstance(exp.backend, NumpyBackendConfig):
        raise SystemExit(f"bench/site.py runs numpy-backend experiments, not {exp.backend.name!r}")
    backend = InstantBackend(exp.backend, a.site_id, Path(a.state_dir), a.model)
    SiteDaemon(
        transport,
        exp,
        a.site_id,
        backend,
        Path(a.state_dir),  # type: ignore[arg-type]
        ClientMetrics(CollectorRegistry()),
    ).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
