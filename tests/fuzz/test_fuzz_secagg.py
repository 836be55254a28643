"""Fuzz: the secure-aggregation primitives (common/secagg.py). What a hostile server or
peer sends (an encrypted share, a revealed share) is refused with a SecAggError or
accepted, never another exception; masks cancel for any roster, block position and
values; any t of n shares reconstruct; FixedPoint.choose keeps its no-overflow bound."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from dvla.common.secagg import (
    MAX_MASK_ELEMENTS,
    PRIME,
    SHARE_CIPHERTEXT_BYTES,
    FixedPoint,
    SecAggError,
    Share,
    SiteKeys,
    add_into,
    decrypt_share,
    encrypt_share,
    mask_block,
    pair_sign,
    reconstruct,
    split,
    unmask_block,
)

_A, _B = SiteKeys.generate(), SiteKeys.generate()
_KEY = _A.share_key(_B.public_bytes(), b"ctx")
_SHARE = split(bytes(range(32)), 3, 2, bytes(32))[0]
_GOOD = encrypt_share(_KEY, b"ctx", "a", "b", _SHARE)
SEED = st.binary(min_size=32, max_size=32)


@given(st.binary(max_size=2 * SHARE_CIPHERTEXT_BYTES), st.integers(-5, 70_000))
@example(_GOOD[:-1] + bytes([_GOOD[-1] ^ 1]), _SHARE.x)
@example(_GOOD, _SHARE.x + 1)
def test_encrypted_shares_decrypt_or_refuse(blob: bytes, x: int) -> None:
    try:
        got = decrypt_share(_KEY, b"ctx", "a", "b", x, blob)
    except SecAggError:
        return
    assert got == _SHARE and blob == _GOOD  # forging a tag is not what fuzzing finds


@given(st.lists(st.tuples(st.integers(-3, 70_000), st.binary(max_size=70)), max_size=6))
@example([(1, PRIME.to_bytes(66, "big")), (2, bytes(66))])
def test_revealed_shares_reconstruct_or_refuse(raw: list[tuple[int, bytes]]) -> None:
    try:
        shares = [Share(x, y) for x, y in raw]
        secret = reconstruct(shares, 3)
    except SecAggError:
        return
    assert len(secret) == 32


@given(st.data(), st.integers(1, 12), SEED, SEED)
def test_any_t_of_n_shares_reconstruct(
    data: st.DataObject, n: int, secret: bytes, seed: bytes
) -> None:
    t = data.draw(st.integers(1, n))
    shares = split(secret, n, t, seed)
    subset = data.draw(st.permutations(shares))[: data.draw(st.integers(t, n))]
    assert reconstruct(subset, t) == secret


FLOATS = st.floats(allow_nan=False, width=32)


@given(
    st.integers(2, 5),
    st.integers(1, 200),
    st.integers(0, MAX_MASK_ELEMENTS),
    st.lists(FLOATS, min_size=1, max_size=200),
    st.floats(1e-6, 1e6),
    st.integers(0, 4),
)
def test_masks_cancel_for_any_roster_and_position(
    k: int, n: int, start: int, pool: list[float], max_abs: float, drop: int
) -> None:
    start = min(start, MAX_MASK_ELEMENTS - n)
    names = [f"s{i}" for i in range(k)]
    keys = {nm: SiteKeys.generate() for nm in names}
    fp = FixedPoint.choose(max_abs, k)
    vals = np.resize(np.array(pool, np.float32), n)
    gone = names[drop] if drop < k else None
    acc, want, one = (np.zeros(n, np.uint32) for _ in range(3))
    for nm in names:
        peers = [
            (keys[nm].pair_seed(keys[o].public_bytes(), b"c"), pair_sign(nm, o))
            for o in names
            if o != nm
        ]
        mask_block(vals, start, fp, 1 / k, keys[nm].self_seed(b"c"), peers, one)
        if nm != gone:
            add_into(acc, one)
            fp.encode(vals, 1 / k, one)
            add_into(want, one)
    alive = [nm for nm in names if nm != gone]
    fixes = (
        []
        if gone is None
        else [
            (keys[v].pair_seed(keys[gone].public_bytes(), b"c"), pair_sign(v, gone)) for v in alive
        ]
    )
    unmask_block(acc, start, [keys[v].self_seed(b"c") for v in alive], fixes, acc)
    np.testing.assert_array_equal(acc, want)
    # Every site's clipped value is the same here, so the sum has no overflow to hide.
    got = acc.view(np.int32).astype(np.float64) / fp.scale
    ref = len(alive) / k * np.clip(vals.astype(np.float64), -max_abs, max_abs)
    # The slack covers float64 rounding of w * x * scale (about 2^-22 of a step here).
    assert (np.abs(got - ref) <= k * fp.step / 2 * (1 + 1e-6)).all()


@given(st.floats(min_value=0, exclude_min=True, allow_infinity=False), st.integers(1, 2**33))
@example(2.0**31 - 1, 1)
@example(5e-324, 1)  # a subnormal: its scale would overflow a float
@example(1.0, 2**32 - 3)
def test_fixed_point_choose_bound(max_abs: float, k: int) -> None:
    try:
        fp = FixedPoint.choose(max_abs, k)
    except ValueError:
        return
    assert max_abs * fp.scale + k / 2 < 2**31 and fp.scale >= 1
    assert fp.max_sites >= k
