"""bf16 conversion, flat layout and manifest comparison."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dvla.common.tensors import (
    Manifest,
    ManifestMismatch,
    TensorSpec,
    bf16_bits_to_f32,
    bf16_has_nonfinite,
    f32_to_bf16_bits,
    flatten_f32,
    unflatten,
)


def test_bf16_rounding_matches_torch() -> None:
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [rng.standard_normal(100_000).astype(np.float32) * 10**e for e in (-8, -3, 0, 3, 30)]
    )
    x = np.concatenate([x, np.array([0.0, -0.0, np.inf, -np.inf, 1e-40], np.float32)])
    ours = f32_to_bf16_bits(x)
    ref = torch.from_numpy(x).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    assert np.array_equal(ours, ref)
    assert np.array_equal(
        bf16_bits_to_f32(ours), torch.from_numpy(x).to(torch.bfloat16).float().numpy()
    )


def test_nan_stays_nan_and_is_detected() -> None:
    bits = f32_to_bf16_bits(np.array([1.0, np.nan], np.float32))
    assert np.isnan(bf16_bits_to_f32(bits)[1])
    assert bf16_has_nonfinite(bits)
    assert bf16_has_nonfinite(f32_to_bf16_bits(np.array([np.inf], np.float32)))
    assert not bf16_has_nonfinite(f32_to_bf16_bits(np.array([3e38, -1e-30], np.float32)))


def test_delta_in_fp32_then_cast_keeps_small_updates() -> None:
    """Why the site subtracts in float32: bf16(local) - bf16(global) loses small steps."""
    rng = np.random.default_rng(1)
    glob = rng.standard_normal(10_000).astype(np.float32)
    local = glob + np.float32(1e-4) * rng.standard_normal(10_000).astype(np.float32)
    true = local - glob
    good = bf16_bits_to_f32(f32_to_bf16_bits(local - glob))
    bad = bf16_bits_to_f32(f32_to_bf16_bits(local)) - bf16_bits_to_f32(f32_to_bf16_bits(glob))
    assert np.abs(good - true).mean() < 0.01 * np.abs(true).mean()
    assert np.abs(bad - true).mean() > 0.5 * np.abs(true).mean()


def test_flatten_unflatten_round_trip_and_checks() -> None:
    m = Manifest.of(
        [
            TensorSpec("a", (2, 3), "float32"),
            TensorSpec("b", (), "bfloat16"),
            TensorSpec("c", (4,), "float32"),
        ]
    )
    arrays = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": np.float32(7.0),
        "c": np.ones(4, np.float32),
    }
    flat = flatten_f32(m, arrays)
    assert flat.tolist() == [0, 1, 2, 3, 4, 5, 7, 1, 1, 1, 1]
    back = unflatten(m, flat)
    assert back["a"].shape == (2, 3) and back["b"].shape == () and float(back["b"]) == 7.0
    with pytest.raises(KeyError, match="'c'"):
        flatten_f32(m, {"a": arrays["a"], "b": arrays["b"]})
    with pytest.raises(ValueError, match="shape"):
        flatten_f32(m, dict(arrays, c=np.ones(5, np.float32)))


def test_manifest_mismatch_names_the_first_differing_tensor() -> None:
    a = Manifest.of([TensorSpec("x", (2,), "float32"), TensorSpec("y", (3,), "float32")])
    b = Manifest.of([TensorSpec("x", (2,), "float32"), TensorSpec("y", (4,), "float32")])
    with pytest.raises(ManifestMismatch, match=r"tensor #1 differs: round has 'y' shape \[3\]"):
        a.check_same(b)
    c = Manifest.of([*a.tensors, TensorSpec("z", (1,), "bfloat16")])
    with pytest.raises(ManifestMismatch, match=r"first extra tensor .*'z'"):
        a.check_same(c)
    a.check_same(Manifest.of(a.tensors))
    with pytest.raises(ValueError, match="twice"):
        Manifest.of([TensorSpec("x", (1,), "float32")] * 2)
    with pytest.raises(ValueError, match="valid"):
        Manifest.of([TensorSpec("x", (1,), "int8")])
