"""The bulk path's numba kernels (common/bf16_kernels.py) against the numpy forms they
stand in for: the same bytes, bit for bit, on every float32 pattern class.

Each test runs the public function twice on the same input of FAST_MIN elements or more:
once as shipped (the kernel) and once with FAST_MIN raised past the input (numpy).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvla.common import codec, tensors
from dvla.common.config import FedAvgConfig, FedProxConfig
from dvla.server import aggregate as aggregate_mod
from dvla.server.aggregate import SpooledUpdate, aggregate
from dvla.server.strategies import build_strategy

N = 3 * tensors.FAST_MIN + 123  # not a multiple of any block


def _numpy_form[T](monkeypatch: pytest.MonkeyPatch, fn: Callable[[], T]) -> T:
    with monkeypatch.context() as m:
        m.setattr(tensors, "FAST_MIN", 1 << 62)
        return fn()


def _every_pattern_class() -> np.ndarray:
    """Random bit patterns (NaNs with any payload, infinities, subnormals, both zeros),
    the ties of rounding to nearest even, values that round up to infinity, and deltas."""
    rng = np.random.default_rng(7)
    bits = rng.integers(0, 1 << 32, size=N, dtype=np.uint64).astype(np.uint32)
    tie = rng.integers(0, 1 << 16, size=4096, dtype=np.uint32) << 16 | 0x8000
    special = np.array(
        [
            0x00000000,
            0x80000000,  # -0
            0x7F800000,
            0xFF800000,  # +-inf
            0x7FC00000,
            0xFFC00001,
            0x7F800001,  # NaNs, one of them signalling
            0x7FFFFFFF,
            0xFFFFFFFF,  # NaNs whose rounding carries
            0x7F7FFFFF,
            0xFF7FFFFF,  # the largest finite: rounds to +-inf
            0x00000001,
            0x807FFFFF,  # subnormals
        ],
        dtype=np.uint32,
    )
    bits[: tie.size] = tie
    bits[tie.size : tie.size + special.size] = special
    out = bits.view(np.float32).copy()
    out[-4096:] = rng.standard_normal(4096).astype(np.float32) * np.float32(1e-4)
    return out


def test_the_kernel_casts_float32_to_bfloat16_bit_for_bit_as_numpy(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    x = _every_pattern_class()
    ours = tensors.f32_to_bf16_bits(x)
    ref = _numpy_form(monkeypatch, lambda: tensors.f32_to_bf16_bits(x))
    assert ours.dtype == np.uint16 and ours.shape == x.shape
    np.testing.assert_array_equal(ours, ref)
    # NaN stays NaN (quiet), even where rounding carries past the sign bit (the numpy form
    # once cast 0x7FFFFFFF to -0); finite values round to nearest even, as torch's does.
    nan = np.isnan(x)
    assert ((ours[nan] & 0x7F80) == 0x7F80).all() and ((ours[nan] & 0x7F) != 0).all()
    assert ours[np.flatnonzero(x.view(np.uint32) == 0x7F7FFFFF)[0]] == 0x7F80
    # Into a given buffer, a read-only source too (the bytes gRPC and zstd hand out).
    ro = np.frombuffer(x.tobytes(), dtype=np.float32)
    into = np.zeros(N, dtype=np.uint16)
    assert np.shares_memory(tensors.f32_to_bf16_bits(ro, out=into), into)
    np.testing.assert_array_equal(into, ref)


@pytest.mark.parametrize("source", ["bytes", "array"])
def test_byte_planes_split_and_join_as_numpy(monkeypatch: pytest.MonkeyPatch, source: str) -> None:
    bits = tensors.f32_to_bf16_bits(_every_pattern_class())
    raw: Any = bits.tobytes() if source == "bytes" else bits
    view = memoryview(raw).cast("B")
    planes = bytes(codec._shuffle(view, 2))
    assert planes == bytes(_numpy_form(monkeypatch, lambda: codec._shuffle(view, 2)))
    lo, hi = np.frombuffer(planes, np.uint8).reshape(2, -1)
    np.testing.assert_array_equal(lo, bits & 0xFF)
    np.testing.assert_array_equal(hi, bits >> 8)
    data: Any = planes if source == "bytes" else bytearray(planes)
    back = bytes(codec._unshuffle(data, 2))
    assert back == bits.tobytes()
    assert back == bytes(_numpy_form(monkeypatch, lambda: codec._unshuffle(data, 2)))
    out = memoryview(bytearray(len(planes)))
    codec._unshuffle(data, 2, out)
    assert bytes(out) == bits.tobytes()


def _spooled(tmp: Path, rng: np.random.Generator, k: int, huge: bool) -> list[SpooledUpdate]:
    ups = []
    for i in range(k):
        p = tmp / f"site-{i}.bin"
        d = rng.standard_normal(N).astype(np.float32) * np.float32(10.0 ** -(i + 2))
        if huge:
            d[:8] = np.float32(3e38)  # near the top of float32's range
        d[8:16] = np.float32(-0.0)  # a mean of -0.0 terms is +0.0 (0 + term), as numpy's
        tensors.f32_to_bf16_bits(d).tofile(p)
        ups.append(SpooledUpdate(f"site-{i}", p, float(7 + 5 * i)))
    return ups


@pytest.mark.parametrize("window", [None, 12288])
@pytest.mark.parametrize("clip_norm", [None, 0.05])
@pytest.mark.parametrize(
    "cfg", [FedAvgConfig(), FedAvgConfig(server_lr=0.5), FedProxConfig(mu=0.1)]
)
def test_a_fedavg_fold_gives_the_same_master_as_the_numpy_passes(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    cfg: Any,
    clip_norm: float | None,
    window: int | None,
) -> None:
    """Bit for bit, whatever the spools' mapped windows (12 KiB: smaller than a block,
    so each block is mapped on its own)."""
    if window is not None:
        monkeypatch.setattr(aggregate_mod, "WINDOW_BYTES", window)
    rng = np.random.default_rng(3)
    ups = _spooled(tmp_path, rng, 3, huge=clip_norm is None)  # clipping would hide them
    start = rng.standard_normal(N).astype(np.float32)
    start[8:16] = np.float32(-0.0)  # master -0.0 + mean +0.0 is +0.0
    ours, ref = start.copy(), start.copy()
    aggregate(ours, ups, build_strategy(cfg), {}, 1, clip_norm=clip_norm)
    _numpy_form(
        monkeypatch, lambda: aggregate(ref, ups, build_strategy(cfg), {}, 1, clip_norm=clip_norm)
    )
    np.testing.assert_array_equal(ours.view(np.uint32), ref.view(np.uint32))
    assert not np.array_equal(ours, start)


def test_a_large_scope_loads_the_kernels_before_its_first_round_and_a_small_one_never() -> None:
    """preload_fast_kernels, as the daemons call it once the scope is known (a fresh
    interpreter each: the kernels are loaded in this one already)."""
    code = (
        "import sys, threading\n"
        "from dvla.common import tensors\n"
        "tensors.preload_fast_kernels(int(sys.argv[1]))\n"
        "for t in threading.enumerate():\n"
        "    if t.name == 'dvla-kernels-load': t.join()\n"
        "print('dvla.common.bf16_kernels' in sys.modules, 'numba' in sys.modules)\n"
    )

    def loaded(size: int) -> str:
        out = subprocess.run(
            [sys.executable, "-c", code, str(size)], capture_output=True, text=True, check=True
        )
        return out.stdout.strip()

    assert loaded(tensors.FAST_MIN) == "True True"
    assert loaded(tensors.FAST_MIN - 1) == "False False"


def test_without_numba_the_numpy_forms_give_the_same_bytes() -> None:
    """A numba that cannot load (say, a numpy newer than it supports) costs speed only."""
    x = _every_pattern_class()
    want = tensors.f32_to_bf16_bits(x)
    code = (
        "import sys\n"
        "sys.modules['numba'] = None  # import numba raises ImportError\n"
        "import numpy as np\n"
        "from dvla.common import codec, tensors\n"
        "from dvla.common.logs import configure_logging\n"
        "configure_logging('info', json_logs=True)  # to stderr\n"
        "x = np.frombuffer(sys.stdin.buffer.read(), dtype=np.float32)\n"
        "bits = tensors.f32_to_bf16_bits(x)\n"
        "planes = codec._shuffle(memoryview(bits).cast('B'), 2)\n"
        "assert bytes(codec._unshuffle(bytes(planes), 2)) == bits.tobytes()\n"
        "assert 'dvla.common.bf16_kernels' not in sys.modules\n"
        "sys.stdout.buffer.write(bits.tobytes())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], input=x.tobytes(), capture_output=True, check=True
    )
    assert out.stdout == want.tobytes()
    assert out.stderr.count(b'"event": "kernels.unavailable"') == 1, out.stderr[-2000:]
