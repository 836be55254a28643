"""Secure-aggregation primitives: masks cancel, a dropout is recoverable, shares and keys
refuse what is wrong, and the fixed point cannot overflow (common/secagg.py)."""

from __future__ import annotations

import itertools
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from dvla.common.secagg import (
    MAX_MASK_ELEMENTS,
    PRIME,
    SHARE_CIPHERTEXT_BYTES,
    SHARE_Y_BYTES,
    FixedPoint,
    SecAggError,
    Share,
    SiteKeys,
    add_into,
    commit,
    commit_secret,
    decrypt_share,
    encrypt_share,
    mask_block,
    pair_sign,
    prg_into,
    reconstruct,
    split,
    unmask_block,
)

# numpy must wrap uint32 silently and never upcast: a warning here is a bug.
pytestmark = pytest.mark.filterwarnings("error")

CTX = b"experiment-hash|round-7|roster-digest"
START = 3 * 65536  # a block past the first: masks are position-dependent


def _prg(seed: bytes, start: int, n: int) -> np.ndarray:
    out = np.empty(n, np.uint32)
    prg_into(seed, start, out)
    return out


def _round(k: int, n: int, seed: int, max_abs: float = 0.5):  # type: ignore[no-untyped-def]
    """K sites' deltas, weights, keys and masked uploads of one block."""
    rng = np.random.default_rng(seed)
    names = [f"site-{i:02d}" for i in rng.permutation(k)]
    keys = {name: SiteKeys.generate() for name in names}
    weights = rng.dirichlet(np.ones(k)) * 0.999
    deltas = {name: rng.normal(0, max_abs / 3, n).astype(np.float32) for name in names}
    deltas[names[0]][:7] = 5 * max_abs  # a few past the clip (and the normal's tails)
    fp = FixedPoint.choose(max_abs, k)
    uploads, plain = {}, {}
    for name, w in zip(names, weights, strict=True):
        peers = [
            (keys[name].pair_seed(keys[o].public_bytes(), CTX), pair_sign(name, o))
            for o in names
            if o != name
        ]
        out = np.empty(n, np.uint32)
        clipped = mask_block(
            deltas[name], START, fp, float(w), keys[name].self_seed(CTX), peers, out
        )
        assert clipped == int((np.abs(deltas[name]) > max_abs).sum())
        uploads[name] = out
        plain[name] = np.empty(n, np.uint32)
        fp.encode(deltas[name], float(w), plain[name])
    ref = sum(
        float(w) * np.clip(deltas[nm].astype(np.float64), -max_abs, max_abs)
        for nm, w in zip(names, weights, strict=True)
    )
    return names, keys, fp, uploads, plain, ref


def _assert_close_to(fp: FixedPoint, total: np.ndarray, k: int, ref: np.ndarray) -> None:
    exact = total.view(np.int32) / fp.scale
    assert np.abs(exact - ref).max() <= k * fp.step / 2 * (1 + 1e-6)  # + float64 rounding
    decoded = fp.decode(total)
    assert decoded.dtype == np.float32
    slack = k * fp.step / 2 + np.spacing(np.abs(ref).astype(np.float32)).astype(np.float64)
    assert (np.abs(decoded.astype(np.float64) - ref) <= slack).all()


@pytest.mark.parametrize("k", [3, 4, 5])
def test_masked_sum_unmasks_to_the_weighted_sum(k: int) -> None:
    n = 4000
    names, keys, fp, uploads, plain, ref = _round(k, n, seed=k)
    acc = np.zeros(n, np.uint32)
    for name in names:
        add_into(acc, uploads[name])
    unmask_block(acc, START, [keys[nm].self_seed(CTX) for nm in names], [], acc)
    want = np.zeros(n, np.uint32)
    for name in names:
        add_into(want, plain[name])
    np.testing.assert_array_equal(acc, want)  # exact: the masks cancel mod 2^32
    _assert_close_to(fp, acc, k, ref)
    # One upload alone looks like noise next to its plain encoding.
    one = uploads[names[1]].astype(np.float64)
    assert abs(np.corrcoef(one, plain[names[1]].view(np.int32))[0, 1]) < 0.1


def test_a_dropped_site_is_cancelled_by_the_survivors_corrections() -> None:
    n = 3000
    names, keys, _, uploads, plain, _ = _round(4, n, seed=11)
    dropped, survivors = names[2], [nm for nm in names if nm != names[2]]
    acc = np.zeros(n, np.uint32)
    for name in survivors:
        add_into(acc, uploads[name])
    # Each survivor v reveals s_vd with the sign it applied; the server knows the roster.
    corrections = [
        (keys[v].pair_seed(keys[dropped].public_bytes(), CTX), pair_sign(v, dropped))
        for v in survivors
    ]
    out = np.empty(n, np.uint32)
    unmask_block(acc, START, [keys[v].self_seed(CTX) for v in survivors], corrections, out)
    want = np.zeros(n, np.uint32)
    for v in survivors:
        add_into(want, plain[v])
    np.testing.assert_array_equal(out, want)
    # Without the corrections the survivors' sum stays masked.
    unmask_block(acc, START, [keys[v].self_seed(CTX) for v in survivors], [], out)
    assert (out != want).mean() > 0.99


def test_mask_random_access_is_a_slice_of_one_expansion() -> None:
    seed = os.urandom(32)
    n = (1 << 18) + 70_000  # past one internal chunk
    whole = _prg(seed, 0, n)
    for start in [0, 1, 15, 16, 17, 65536 - 3, 65536, (1 << 18) - 5, (1 << 18) + 9]:
        for size in [1, 33, 4096]:
            np.testing.assert_array_equal(_prg(seed, start, size), whole[start : start + size])
    np.testing.assert_array_equal(_prg(seed, 5, n - 5), whole[5:])
    offset = np.int64(17)  # an offset computed by numpy is accepted too
    np.testing.assert_array_equal(_prg(seed, offset, 3), whole[17:20])  # type: ignore[arg-type]
    assert not np.array_equal(_prg(os.urandom(32), 0, 64), whole[:64])


def test_mask_is_the_chacha20_keystream() -> None:
    # RFC 8439 A.1 test vector 1: zero key, zero nonce, counter 0; elements little-endian.
    ks = bytes.fromhex("76b8e0ada0f13d90405d6ae55386bd28bdd219b8a08ded1aa836efcc8b770dc7")
    np.testing.assert_array_equal(_prg(bytes(32), 0, 8), np.frombuffer(ks, "<u4"))
    np.testing.assert_array_equal(_prg(bytes(32), 3, 5), np.frombuffer(ks, "<u4")[3:])


def test_mask_span_is_bounded() -> None:
    seed = os.urandom(32)
    _prg(seed, MAX_MASK_ELEMENTS - 20, 20)  # the last elements of the stream exist
    for start in [-1, MAX_MASK_ELEMENTS - 19]:
        with pytest.raises(ValueError, match="out of range"):
            _prg(seed, start, 20)
    with pytest.raises(SecAggError, match="32 bytes"):
        _prg(b"short", 0, 4)
    with pytest.raises(ValueError, match="uint32"):
        prg_into(seed, 0, np.empty(4, np.int32))


def test_mask_block_refuses_bad_inputs() -> None:
    fp = FixedPoint.choose(1.0, 3)
    vals, out, seed = np.zeros(8, np.float32), np.empty(8, np.uint32), os.urandom(32)
    with pytest.raises(ValueError, match=r"weight=0.0: must be in \(0, 1\]"):
        mask_block(vals, 0, fp, 0.0, seed, [], out)
    with pytest.raises(ValueError, match=r"sign must be \+1 or -1"):
        mask_block(vals, 0, fp, 0.5, seed, [(seed, 2)], out)
    with pytest.raises(ValueError, match="match the block's 8"):
        mask_block(vals, 0, fp, 0.5, seed, [], np.empty(9, np.uint32))
    with pytest.raises(ValueError, match="NaN"):
        mask_block(np.full(8, np.nan, np.float32), 0, fp, 0.5, seed, [], out)
    with pytest.raises(ValueError, match="float32"):
        mask_block(vals.astype(np.float64), 0, fp, 0.5, seed, [], out)
    with pytest.raises(SecAggError, match="itself"):
        pair_sign("a", "a")


@pytest.mark.parametrize("k", [1, 3, 100, 10_000])
@pytest.mark.parametrize("max_abs", [1e-3, 1.0, 7.5, 3e6])
def test_fixed_point_choose_is_the_finest_scale_that_cannot_overflow(
    k: int, max_abs: float
) -> None:
    fp = FixedPoint.choose(max_abs, k)
    assert fp.scale >= 1 and np.log2(fp.scale).is_integer()
    assert max_abs * fp.scale + k / 2 < 2**31 <= max_abs * 2 * fp.scale + k / 2
    assert fp.max_sites >= k and fp.step == 1 / fp.scale
    # The worst case: every site at +max_abs (and at -max_abs), weights summing to 1.
    for sign in (1, -1):
        vals = np.full(4, sign * max_abs * 10, np.float32)
        w = 1.0 / k
        acc, one = np.zeros(4, np.uint32), np.empty(4, np.uint32)
        for _ in range(min(k, 200)):
            assert fp.encode(vals, w, one) == 4
            add_into(acc, one)
        got = acc.view(np.int32).astype(np.int64)
        assert (np.abs(got) <= max_abs * fp.scale * min(k, 200) / k + k / 2).all()
        assert (np.sign(got) == sign).all()  # no wrap into the other sign


def test_fixed_point_refusals() -> None:
    for bad in [0.0, -1.0, float("nan"), float("inf")]:
        with pytest.raises(ValueError, match="max_abs"):
            FixedPoint.choose(bad, 3)
    for sites in [0, -2]:
        with pytest.raises(ValueError, match="num_sites"):
            FixedPoint.choose(1.0, sites)
    with pytest.raises(ValueError, match="no scale >= 1"):
        FixedPoint.choose(2.0**31, 1)
    with pytest.raises(ValueError, match="no scale >= 1"):
        FixedPoint.choose(1.0, 2**32)
    with pytest.raises(ValueError, match="too small"):
        FixedPoint.choose(5e-324, 1)
    with pytest.raises(ValueError, match="power of 2"):
        FixedPoint(bits=32, scale=3.0, max_abs=1.0)
    with pytest.raises(ValueError, match="only 32"):
        FixedPoint(bits=16, scale=2.0, max_abs=1.0)
    with pytest.raises(ValueError, match="overflows int32"):
        FixedPoint(bits=32, scale=2.0**31, max_abs=1.0)


def test_shamir_any_t_of_n_reconstructs_and_fewer_refuse() -> None:
    secret, seed = os.urandom(32), os.urandom(32)
    shares = split(secret, 5, 3, seed)
    assert [s.x for s in shares] == [1, 2, 3, 4, 5]
    assert all(len(s.y) == SHARE_Y_BYTES for s in shares)
    for combo in itertools.permutations(shares, 3):
        assert reconstruct(list(combo), 3) == secret
    assert reconstruct(shares, 3) == secret
    with pytest.raises(SecAggError, match="2 shares cannot reconstruct a 3-of-n"):
        reconstruct(shares[:2], 3)
    with pytest.raises(SecAggError, match="duplicate share x"):
        reconstruct([shares[0], shares[1], shares[0]], 3)
    assert split(secret, 5, 3, seed) == shares  # a restarted site deals the same shares
    assert split(secret, 5, 4, seed)[0] != shares[0]
    assert split(os.urandom(32), 5, 3, seed)[0] != shares[0]


def test_shamir_refuses_bad_shares_and_parameters() -> None:
    with pytest.raises(SecAggError, match="below p"):
        Share(1, PRIME.to_bytes(SHARE_Y_BYTES, "big"))
    with pytest.raises(SecAggError, match="66 bytes"):
        Share(1, bytes(65))
    with pytest.raises(SecAggError, match="x=0"):
        Share(0, bytes(66))
    with pytest.raises(ValueError, match=r"t=6: must be an int in \[1, n=5\]"):
        split(os.urandom(32), 5, 6, os.urandom(32))
    with pytest.raises(SecAggError, match="32 bytes"):
        split(b"short", 5, 3, os.urandom(32))
    # A share off the polynomial by a random amount gives no 32-byte secret (but for
    # 2^-265; a small error only shifts the secret, which is why commitments exist).
    shares = split(os.urandom(32), 5, 3, os.urandom(32))
    bad = Share(shares[0].x, (2**400 + 12345).to_bytes(66, "big"))
    with pytest.raises(SecAggError, match="no 32-byte secret"):
        reconstruct([bad, *shares[1:3]], 3)


def test_commitments_name_a_tampered_share() -> None:
    secret = os.urandom(32)
    shares = split(secret, 4, 2, os.urandom(32))
    published = [commit(CTX, "site-a", s) for s in shares]
    assert len(set(published)) == 4 and all(len(c) == 32 for c in published)
    lie = Share(shares[2].x, (int.from_bytes(shares[2].y, "big") + 1).to_bytes(66, "big"))
    assert commit(CTX, "site-a", lie) != published[2]
    assert commit(CTX, "site-b", shares[2]) != published[2]
    assert commit(CTX + b"x", "site-a", shares[2]) != published[2]
    assert commit(CTX, "site-a", shares[2]) == published[2]
    assert commit_secret(CTX, "site-a", secret) == commit_secret(CTX, "site-a", secret)
    assert commit_secret(CTX, "site-a", secret) != commit_secret(CTX, "site-ab", secret)
    # Length prefixes: moving bytes between fields changes the commitment.
    assert commit_secret(b"ab", "c", secret) != commit_secret(b"a", "bc", secret)


def test_share_transport_round_trip_and_refusals() -> None:
    a, b = SiteKeys.generate(), SiteKeys.generate()
    key = a.share_key(b.public_bytes(), CTX)
    assert key == b.share_key(a.public_bytes(), CTX)
    share = split(os.urandom(32), 3, 2, os.urandom(32))[1]
    blob = encrypt_share(key, CTX, "site-a", "site-b", share)
    assert len(blob) == SHARE_CIPHERTEXT_BYTES
    assert encrypt_share(key, CTX, "site-a", "site-b", share) != blob  # fresh nonce
    assert decrypt_share(key, CTX, "site-a", "site-b", share.x, blob) == share
    for pos in [0, 11, 12, 50, len(blob) - 1]:
        bad = bytearray(blob)
        bad[pos] ^= 0x40
        with pytest.raises(SecAggError, match="does not authenticate"):
            decrypt_share(key, CTX, "site-a", "site-b", share.x, bytes(bad))
    refusals = [
        (key, CTX, "site-a", "site-c", share.x, blob),  # another recipient
        (key, CTX, "site-b", "site-a", share.x, blob),  # the other direction
        (key, CTX + b"!", "site-a", "site-b", share.x, blob),  # another round
        (key, CTX, "site-a", "site-b", share.x + 1, blob),  # another point
        (os.urandom(32), CTX, "site-a", "site-b", share.x, blob),
    ]
    for args in refusals:
        with pytest.raises(SecAggError, match="does not authenticate"):
            decrypt_share(*args)
    for size in [0, len(blob) - 1, len(blob) + 1, 10_000]:
        with pytest.raises(SecAggError, match=f"{SHARE_CIPHERTEXT_BYTES} bytes, got {size}"):
            decrypt_share(key, CTX, "site-a", "site-b", share.x, (blob * 200)[:size])


def _hkdf(ikm: bytes, info: bytes) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=info).derive(ikm)


def test_seeds_follow_the_documented_derivation() -> None:
    a, b = X25519PrivateKey.generate(), X25519PrivateKey.generate()
    ka, kb = SiteKeys(a), SiteKeys(b)
    shared = a.exchange(b.public_key())
    pb = kb.public_bytes()
    assert ka.pair_seed(pb, CTX) == _hkdf(shared, b"dvla-secagg/pair/v1" + CTX)
    assert ka.pair_seed(pb, CTX) == kb.pair_seed(ka.public_bytes(), CTX)
    assert ka.pair_seed(pb, CTX) != ka.pair_seed(pb, CTX + b"1")
    assert ka.share_key(pb, CTX) == _hkdf(shared, b"dvla-secagg/share/v1" + CTX)
    assert ka.self_seed(CTX) == _hkdf(a.private_bytes_raw(), b"dvla-secagg/self/v1" + CTX)
    assert len({ka.self_seed(CTX), ka.dealing_seed(CTX), ka.pair_seed(pb, CTX)}) == 3
    assert X25519PublicKey.from_public_bytes(ka.public_bytes()) is not None


def test_peer_public_keys_are_validated() -> None:
    k = SiteKeys.generate()
    with pytest.raises(SecAggError, match="low-order point"):
        k.pair_seed(bytes(32), CTX)
    with pytest.raises(SecAggError, match="low-order point"):
        k.share_key((1).to_bytes(32, "little"), CTX)
    with pytest.raises(SecAggError, match="must be 32 bytes"):
        k.pair_seed(bytes(31), CTX)
    with pytest.raises(SecAggError, match="own"):
        k.pair_seed(k.public_bytes(), CTX)


def test_keys_persist_0600_and_reload_identically(tmp_path: Path) -> None:
    path = tmp_path / "state" / "secagg.key"
    first = SiteKeys.load_or_create(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.stat().st_size == 32
    assert sorted(p.name for p in path.parent.iterdir()) == ["secagg.key"]  # no temporary
    again = SiteKeys.load_or_create(path)
    assert again.public_bytes() == first.public_bytes()
    assert again.self_seed(CTX) == first.self_seed(CTX)
    path.chmod(0o644)
    with pytest.raises(SecAggError, match=r"mode 0644.*chmod 600"):
        SiteKeys.load_or_create(path)
    path.chmod(0o600)
    path.write_bytes(bytes(33))
    with pytest.raises(SecAggError, match="holds 33 bytes"):
        SiteKeys.load_or_create(path)
    (tmp_path / "dir.key").mkdir()
    with pytest.raises(SecAggError, match="not a regular file"):
        SiteKeys.load_or_create(tmp_path / "dir.key")
