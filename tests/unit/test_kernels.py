"""The strategies' numba kernels against the numpy passes they replaced: bit for bit.

test_strategies.py checks the maths against float64 references with a tolerance; these
check that the fused kernels changed no float32 result at all.
"""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

from dvla.server.strategies import kernels
from dvla.server.strategies.robust import selection_network, sorted_rows

F = np.float32


def _numpy_fedopt(variant, x, m, v, d, b1, b2, lr, tau):  # type: ignore[no-untyped-def]
    """The numpy passes FedOpt ran before the kernels (one ufunc each, in cache)."""
    tmp = np.empty_like(d)
    d = d.copy()
    m *= b1
    np.multiply(d, 1 - b1, out=tmp)
    m += tmp
    sq = np.square(d, out=d)
    if variant == "fedadam":
        v *= b2
        sq *= 1 - b2
        v += sq
    elif variant == "fedyogi":
        np.subtract(v, sq, out=tmp)
        np.copysign(sq, tmp, out=tmp)
        tmp *= 1 - b2
        v -= tmp
    else:
        v += sq
    np.sqrt(v, out=tmp)
    tmp += tau
    np.divide(m, tmp, out=tmp)
    tmp *= lr
    x += tmp


@pytest.mark.parametrize("variant", ["fedadam", "fedyogi", "fedadagrad"])
def test_fedopt_steps_are_bit_identical_to_the_numpy_passes(variant: str) -> None:
    rng = np.random.default_rng(7)
    n = 70_001  # not a multiple of any vector width
    b1, b2, lr, tau = F(0.9), F(0.99), F(1e-3), F(1e-3)
    x0 = rng.standard_normal(n, dtype=F) * F(0.02)
    got = [x0.copy(), np.zeros(n, F), np.zeros(n, F)]
    want = [x0.copy(), np.zeros(n, F), np.zeros(n, F)]
    for _ in range(4):
        d = rng.standard_normal(n, dtype=F) * F(1e-4)
        d[:10] = 0  # zero pseudo-gradient: v == sq == 0 for Yogi's sign
        kind = kernels.FEDOPT_VARIANTS.index(variant)
        kernels.fedopt_step(kind, *got, d, b1, 1 - b1, b2, 1 - b2, lr, tau)
        _numpy_fedopt(variant, *want, d, b1, b2, lr, tau)
    for g, w in zip(got, want, strict=True):
        assert g.tobytes() == w.tobytes()


def test_fedavgm_step_is_bit_identical_to_the_numpy_passes() -> None:
    rng = np.random.default_rng(8)
    n = 10_007
    x, v = rng.standard_normal(n, dtype=F), np.zeros(n, F)
    xr, vr = x.copy(), v.copy()
    mu, lr = F(0.9), F(0.7)
    for _ in range(3):
        d = rng.standard_normal(n, dtype=F) * F(1e-3)
        kernels.fedavgm_step(x, v, d, mu, lr)
        vr *= mu
        vr += d
        xr += lr * vr
    assert x.tobytes() == xr.tobytes() and v.tobytes() == vr.tobytes()


def _kept(n: int) -> list[tuple[int, ...]]:
    """The positions the median and a few trimmed means need."""
    keeps = [(n // 2,) if n % 2 else (n // 2 - 1, n // 2)]
    keeps += [tuple(range(k, n - k)) for k in range(1, (n + 1) // 2)]
    return keeps


@pytest.mark.parametrize("n", range(1, 13))
def test_pruned_network_sorts_every_0_1_input(n: int) -> None:
    # The 0-1 principle: a comparator network that sorts every 0/1 input sorts every input,
    # so all 2^n binary columns at once prove the pruned network for n wires.
    cols = np.array(list(itertools.product((0.0, 1.0), repeat=n)), dtype=F).T.copy()
    want = np.sort(cols, axis=0)
    for keep in _kept(n):
        rows = sorted_rows(cols.copy(), keep)
        for k in keep:
            assert np.array_equal(rows[k], want[k]), (n, keep, k)


@pytest.mark.parametrize("n", [2, 8, 13, 32, 33])
def test_sorted_rows_match_numpy_sort(n: int) -> None:
    a = np.random.default_rng(n).standard_normal((n, 3001), dtype=F)
    want = np.sort(a, axis=0)
    for keep in _kept(n)[:3]:
        rows = sorted_rows(a.copy(), keep)
        for k in keep:
            assert rows[k].tobytes() == want[k].tobytes()
    # A strided view (the last, shorter block of a reused buffer) sorts the same.
    big = np.zeros((n, 4000), F)
    big[:, :3001] = a
    rows = sorted_rows(big[:, :3001], _kept(n)[0])
    for k in _kept(n)[0]:
        assert np.array_equal(rows[k], want[k])


def test_network_is_pruned_to_what_the_median_needs() -> None:
    assert len(selection_network(8, tuple(range(8)))) == 19  # Batcher's merge-exchange
    assert len(selection_network(8, (3, 4))) == 17


def test_fold_rows_sums_in_row_order_then_scales() -> None:
    rng = np.random.default_rng(9)
    a = rng.standard_normal((6, 999), dtype=F)
    x = rng.standard_normal(999, dtype=F)
    want = x.copy()
    step = a[1].copy()
    for r in a[2:5]:
        step += r
    step *= F(1 / 4)
    step *= F(0.5)
    want += step
    kernels.fold_rows(x, a.copy(), 1, 4, F(1 / 4), F(0.5))
    assert x.tobytes() == want.tobytes()


def test_a_fedavg_server_does_not_load_numba() -> None:
    code = (
        "import sys\n"
        "from dvla.common.config import FedAvgConfig, FedProxConfig\n"
        "from dvla.server import federation\n"
        "from dvla.server.strategies import build_strategy\n"
        "build_strategy(FedAvgConfig()); build_strategy(FedProxConfig())\n"
        "assert 'numba' not in sys.modules, 'numba was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
