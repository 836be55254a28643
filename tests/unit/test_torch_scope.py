"""A torch backend's own bfloat16 delta (TorchScopeBlocks.read_delta_bf16) is bit for bit
numpy's cast of its float32 delta, so the daemon's delta stream is the same bytes either
way (client/scope_stream.py takes the torch path when a backend offers it)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from dvla.client.backends.torch_scope import MemorySnapshot, TorchScopeBlocks
from dvla.client.scope_stream import ScopeStream
from dvla.common.tensors import Manifest, TensorSpec, f32_to_bf16_bits


class Blocks(TorchScopeBlocks):
    def __init__(self, scope: dict[str, torch.Tensor], glob: dict[str, torch.Tensor]) -> None:
        self._scope_names = list(scope)
        self._scope = list(scope.values())
        self._global = MemorySnapshot([glob[n] for n in scope])


class NumpyCastOnly:
    """The same blocks without the torch cast: the daemon casts with numpy."""

    def __init__(self, inner: Blocks) -> None:
        self.read_delta = inner.read_delta

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(name)


def _awkward(n: int, seed: int) -> np.ndarray:
    """Values a rounding must get right: ties, subnormals, near-overflow, signed zeros."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(n).astype(np.float32) * np.float32(1e-3)
    u = x.view(np.uint32)
    u[:64] = (u[:64] & 0xFFFF0000) | 0x8000  # exact ties: round to even
    x[64:72] = np.float32(1e-40) * np.arange(1, 9, dtype=np.float32)  # subnormals
    x[72:76] = [3.3e38, -3.3e38, 3.4e38, -3.39e38]  # some round to +-Inf
    x[76:78] = [0.0, -0.0]
    return x


def test_the_torch_cast_is_numpys_cast_bit_for_bit() -> None:
    local = {"a": torch.from_numpy(_awkward(5000, 0)), "b": torch.from_numpy(_awkward(777, 1))}
    glob = {n: torch.zeros_like(t) for n, t in local.items()}
    glob["b"] = torch.from_numpy(_awkward(777, 2)).to(torch.bfloat16)  # a bf16 site
    blocks = Blocks(local, glob)
    for name, (start, stop) in (("a", (0, 5000)), ("a", (3, 4099)), ("b", (0, 777))):
        got = np.empty(stop - start, dtype=np.uint16)
        blocks.read_delta_bf16(name, start, stop, got)
        want = f32_to_bf16_bits(blocks.read_delta(name, start, stop))
        assert np.array_equal(got, want), name


def test_the_delta_stream_is_the_same_bytes_through_either_cast() -> None:
    local = {"a": torch.from_numpy(_awkward(5000, 3)), "b": torch.from_numpy(_awkward(777, 4))}
    glob = {n: torch.from_numpy(_awkward(t.numel(), 5)) for n, t in local.items()}
    blocks = Blocks(local, glob)
    manifest = Manifest.of(TensorSpec(n, tuple(t.shape), "float32") for n, t in local.items())
    chunk = 4096  # bytes: 2048 bf16 elements, so chunks straddle the two tensors
    fast = ScopeStream(manifest, blocks, chunk)  # type: ignore[arg-type]
    slow = ScopeStream(manifest, NumpyCastOnly(blocks), chunk)  # type: ignore[arg-type]
    chunks = -(-manifest.numel * 2 // chunk)
    assert chunks == 3
    for seq in range(chunks):
        assert bytes(fast.delta_chunk(seq)) == bytes(slow.delta_chunk(seq)), seq


def test_a_global_written_from_bf16_bits_is_the_float32_write_bit_for_bit() -> None:
    """write_scope_bf16 (torch widens the wire's bits) lands the same float32 values as
    the daemon's numpy widening into write_scope, for float32 and bfloat16 parameters."""
    manifest = Manifest.of(
        [TensorSpec("a", (5000,), "float32"), TensorSpec("b", (777,), "float32")]
    )
    bits = f32_to_bf16_bits(_awkward(manifest.numel, 6))
    raw = bits.tobytes()  # read-only, as the bytes off the wire are

    def received(dtype: torch.dtype, widen: bool) -> list[torch.Tensor]:
        scope = {"a": torch.zeros(5000, dtype=dtype), "b": torch.zeros(777, dtype=dtype)}
        blocks = Blocks(scope, {n: t.clone() for n, t in scope.items()})
        target: Any = blocks if widen else NumpyWriteOnly(blocks)
        stream = ScopeStream(manifest, target, 4096)
        for off in range(0, len(raw), 4096):  # chunks straddle the two tensors
            stream.write_global(off, raw[off : off + 4096])
        return list(scope.values())

    for dtype in (torch.float32, torch.bfloat16):
        for got, want in zip(received(dtype, True), received(dtype, False), strict=True):
            assert torch.equal(got.view(-1).float(), want.view(-1).float()), dtype
    flat = torch.cat([t.view(-1) for t in received(torch.float32, True)])
    assert np.array_equal(flat.numpy().view(np.uint32), bits.astype(np.uint32) << 16)


class NumpyWriteOnly:
    """The same blocks without write_scope_bf16: the daemon widens with numpy."""

    def __init__(self, inner: Blocks) -> None:
        self.write_scope = inner.write_scope

    def __getattr__(self, name: str) -> Any:
        raise AttributeError(name)


def test_the_file_snapshot_gives_back_each_tensor_bit_for_bit(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import pytest

    from dvla.client.backends.torch_scope import FileSnapshot

    a = torch.from_numpy(_awkward(5000, 6)).reshape(50, 100)
    b = torch.from_numpy(_awkward(777, 7)).to(torch.bfloat16)  # a bf16 site tensor
    snap = FileSnapshot(tmp_path / "snapshot" / "global.snapshot", [a, b])
    assert (tmp_path / "snapshot" / "global.snapshot").stat().st_size == 5000 * 4 + 777 * 2
    first_a, first_b = a.clone(), b.clone()
    with torch.no_grad():
        a.add_(1.0)  # training moves the parameters; the snapshot keeps the global
    assert torch.equal(snap.block(0, 0, 5000), first_a.reshape(-1))
    assert torch.equal(snap.block(0, 123, 4567), first_a.reshape(-1)[123:4567])
    got_b = snap.block(1, 5, 700)
    assert got_b.dtype == torch.bfloat16 and torch.equal(got_b, first_b[5:700])
    whole = snap.tensors()
    assert whole[0].shape == (50, 100) and torch.equal(whole[0], first_a)
    snap.capture([a, b])  # the next global
    assert torch.equal(snap.block(0, 0, 10), a.reshape(-1)[:10])
    os.truncate(snap.path, 100)  # a file cut under the site is an error, not zeros
    with pytest.raises(OSError, match="short read"):
        snap.block(1, 0, 777)
    snap.close()
