"""The lerobot backend's block methods, as the site daemon drives them: the global written
chunk by chunk through ScopeStream equals set_scope, and the bf16 delta spooled chunk by
chunk equals the whole-array cast of the delta train returns, byte for byte."""

from __future__ import annotations

import numpy as np
import pytest

from dvla.client.backend import TrainPlan
from dvla.client.scope_stream import ScopeStream
from dvla.common.config import TransferConfig
from dvla.common.streams import scope_format
from dvla.common.tensors import f32_to_bf16_bits, flatten_f32
from tests.lerobot.helpers import make_backend, make_exp, perturbed

pytestmark = pytest.mark.lerobot
CHUNK = 4096  # 2,048 bf16 elements: chunks cut across many of a tiny policy's tensors


@pytest.mark.parametrize("policy", ["smolvla", "pi05"])
def test_streamed_global_and_delta_equal_the_whole_scope(
    tiny_policies, synthetic_dataset, tmp_path, policy
):
    exp = make_exp(tiny_policies(policy), synthetic_dataset, policy)
    ref, b = make_backend(exp, tmp_path / "ref"), make_backend(exp, tmp_path / "b")
    manifest = b.manifest()
    g = perturbed(b.get_scope(), seed=4)
    ref.set_scope(g)
    flat = flatten_f32(manifest, g)
    s = ScopeStream(manifest, b, CHUNK)
    assert s.f32_digest() != ScopeStream(manifest, ref, CHUNK).f32_digest()  # not yet set
    # Written piece by piece as ScopeStream.write_global writes a chunk (float32 values
    # here, so the comparison with set_scope is exact).
    per = CHUNK // 4
    for a in range(0, flat.size, per):
        for name, x, y, at in s.pieces(a, min(flat.size, a + per)):
            b.write_scope(name, x, flat[a + at : a + at + y - x])
    b.scope_received()
    assert s.f32_digest() == ScopeStream(manifest, ref, CHUNK).f32_digest()
    res = b.train(TrainPlan(round=0, local_steps=2))
    want = f32_to_bf16_bits(flatten_f32(manifest, {k: res.delta[k] for k in res.delta}))
    transfer = TransferConfig(chunk_size_bytes=CHUNK, compression="none")
    fmt = scope_format(transfer, manifest, "delta")
    got = b"".join(bytes(s.delta_chunk(q)) for q in range(fmt.num_chunks))
    assert got == want.tobytes() and np.any(want != 0)
