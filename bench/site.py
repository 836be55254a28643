"""A transport-bench site: the real SiteDaemon with a backend that trains instantly.

Its "training" returns a fixed small random delta, so the figures the bench prints are
those of the wire, the codec and the aggregation, not of a model.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import grpc
import numpy as np
from prometheus_client import CollectorRegistry

from dvla.client.backend import TrainPlan, TrainResult
from dvla.client.main import fetch_experiment
from dvla.client.metrics import ClientMetrics
from dvla.client.site import SiteDaemon
from dvla.common.chunkwire import federation_stub
from dvla.common.logs import configure_logging
from dvla.common.memory import tune_malloc
from dvla.common.tensors import Manifest, TensorSpec
from dvla.common.wire import CLIENT_CHANNEL_OPTIONS


class InstantBackend:
    name = "bench"
    supports_proximal = True

    def __init__(self, shapes: list[list[int]], site_id: str) -> None:
        self._m = Manifest.of(
            TensorSpec(f"t{i:03d}", tuple(s), "float32") for i, s in enumerate(shapes)
        )
        rng = np.random.default_rng(abs(hash(site_id)) % 2**32)
        n = sum(math.prod(s) for s in shapes)
        # A delta the size of one small AdamW step: bf16 of it compresses like a real one.
        self._delta = rng.standard_normal(n, dtype=np.float32) * 1e-4

    def manifest(self) -> Manifest:
        return self._m

    def get_scope(self) -> dict[str, np.ndarray]:
        # Weights like a trained network's (std 0.02), identical at every site.
        rng = np.random.default_rng(0)
        return {
            s.name: rng.standard_normal(s.shape, dtype=np.float32) * np.float32(0.02)
            for s in self._m.tensors
        }

    def set_scope(self, values: dict[str, np.ndarray]) -> None:
        return None

    def num_train_samples(self) -> int:
        return 1000

    def train(self, plan: TrainPlan) -> TrainResult:
        out, pos = {}, 0
        for s in self._m.tensors:
            out[s.name] = self._delta[pos : pos + s.numel].reshape(s.shape)
            pos += s.numel
        return TrainResult(out, 1000, 10, {"train_loss": 1.0})

    def save_personal(self, directory: Path) -> None:
        return None

    def load_personal(self, directory: Path) -> bool:
        return False


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--server", required=True)
    p.add_argument("--site-id", required=True)
    p.add_argument("--state-dir", required=True)
    a = p.parse_args()
    configure_logging("info", json_logs=True)
    tune_malloc()
    channel = grpc.insecure_channel(a.server, options=CLIENT_CHANNEL_OPTIONS)
    stub = federation_stub(channel)
    exp = fetch_experiment(stub, a.site_id, 120)
    backend = InstantBackend(exp.backend.shapes, a.site_id)  # type: ignore[union-attr]
    SiteDaemon(
        stub,
        exp,
        a.site_id,
        backend,
        Path(a.state_dir),  # type: ignore[arg-type]
        ClientMetrics(CollectorRegistry()),
    ).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
