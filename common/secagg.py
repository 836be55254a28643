"""Secure-aggregation primitives: pairwise and self masks, fixed point, Shamir shares.

The construction is Bonawitz et al. 2017 ("Practical Secure Aggregation for
Privacy-Preserving Machine Learning", section 4), with long-term keys. Site u uploads
``y_u = enc(w_u * delta_u) + PRG(b_u) + sum_v sign_uv * PRG(s_uv)  (mod 2^32)``, where
``s_uv = HKDF(X25519(sk_u, pk_v), "pair" + context)`` is the same for (u, v) and (v, u)
and ``sign_uv`` is +1 for u < v (site-id order) and -1 otherwise, so the pairwise masks
cancel in the sum over all sites. ``b_u = HKDF(sk_u, "self" + context)`` is shared
t-of-n by Shamir over GF(2^521 - 1); the server reconstructs the survivors' ``b_u`` and
subtracts their self masks. For a site that never sent, each survivor v reveals its own
``s_vd`` and the server cancels ``sign_vd * PRG(s_vd)`` (``unmask_block`` corrections).
Seeds and keys are deterministic in (key, context): a restarted site remakes the same
masked stream and deals the same shares.

Masks live in Z_2^32 (numpy uint32 wraps). ``FixedPoint`` maps a site's weighted delta
to int32 two's complement with a power-of-2 scale chosen so that K such inputs cannot
overflow: one site's quantization step is ``1/scale``, the decoded sum's error at most
``K * step / 2`` (plus the float32 rounding of the decoded value).

What this does NOT protect:
- The sum itself (use DP noise for that), nor what the server learns from who dropped.
- Input integrity: a site may upload any values within the clipping bound (poisoning);
  median-type robust aggregation cannot run on masked inputs.
- A server that both reconstructs ``b_u`` and collects survivors' ``s_uv`` for the same u
  learns u's input: the protocol must refuse a late upload from a site it declared
  dropped, and (against an actively lying server) sites must agree on the dropout set,
  which needs signatures this module does not provide.
- Forward secrecy: every seed derives from the long-term private key and a public
  context, so a stolen key file unmasks every past round of that site.
"""

from __future__ import annotations

import hashlib
import math
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers import Cipher, CipherContext, algorithms
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from dvla.common.atomic import create_secret_once

SEED_BYTES = 32
KEY_BYTES = 32
# cryptography refuses a ChaCha20 stream past its 32-bit block counter: 2^32 blocks of
# 16 uint32 elements is the longest mask (68.7 G elements, far past any model).
MAX_MASK_ELEMENTS = 2**36
PRIME = 2**521 - 1  # a Mersenne prime: a 32-byte secret and its shares fit one field
SHARE_Y_BYTES = 66  # ceil(521 / 8)
MAX_SHARES = 65535
# Each Shamir coefficient is 82 HKDF bytes reduced mod p: 656 bits leave a bias of about
# 2^-135 where 66 bytes (528 bits) would leave 2^-7.
_COEFF_BYTES = 82
_NONCE_BYTES = 12
_SHARE_PLAIN_BYTES = 4 + SHARE_Y_BYTES
SHARE_CIPHERTEXT_BYTES = _NONCE_BYTES + _SHARE_PLAIN_BYTES + 16  # nonce | ct | GCM tag
# 256 Ki elements (1 MiB of keystream) per step: measured here 7.2e8 keystream elements/s
# against 6.7e8 at 16 Ki, and small enough to stay in L2 with the block being masked.
_CHUNK = 1 << 18
_ZEROS = bytes(4 * _CHUNK)  # ChaCha20 over zeros is its keystream; immutable, so shareable

_INFO_PAIR = b"dvla-secagg/pair/v1"
_INFO_SHARE_KEY = b"dvla-secagg/share/v1"
_INFO_SELF = b"dvla-secagg/self/v1"
_INFO_DEALING = b"dvla-secagg/dealing/v1"
_INFO_COEFF = b"dvla-secagg/shamir/v1"
_DOM_COMMIT_SHARE = b"dvla-secagg/commit/share/v1"
_DOM_COMMIT_SECRET = b"dvla-secagg/commit/secret/v1"
_DOM_SHARE_AAD = b"dvla-secagg/share-aad/v1"


class SecAggError(ValueError):
    """Bad secure-aggregation input: a tampered share, a wrong key, an invalid peer key."""


def _hkdf(ikm: bytes, info: bytes, length: int = SEED_BYTES) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=length, salt=None, info=info).derive(ikm)


def _lp(data: bytes) -> bytes:
    """Length-prefixed: no two different field lists encode to the same bytes."""
    return len(data).to_bytes(4, "big") + data


def _check_seed(seed: bytes, what: str) -> None:
    if not isinstance(seed, bytes | bytearray) or len(seed) != SEED_BYTES:
        got = len(seed) if isinstance(seed, bytes | bytearray) else type(seed).__name__
        raise SecAggError(f"{what} must be {SEED_BYTES} bytes, got {got}")


# ---------------------------------------------------------------------------- keys


class SiteKeys:
    """A site's long-term X25519 key pair and the per-round seeds derived from it."""

    def __init__(self, private: X25519PrivateKey) -> None:
        self._private = private
        self._raw = private.private_bytes_raw()
        self._public = private.public_key().public_bytes_raw()

    @classmethod
    def generate(cls) -> SiteKeys:
        return cls(X25519PrivateKey.generate())

    @classmethod
    def load_or_create(cls, path: Path) -> SiteKeys:
        """The key at ``path``, created (mode 0600) if absent.

        The new key is written to a 0600 temporary and linked into place: a reader never
        sees a half key or a world-readable one, and of two daemons creating it at once
        both end up with the one that won the link.
        """
        try:
            return cls._load(path)
        except FileNotFoundError:
            pass
        key = X25519PrivateKey.generate()
        if not create_secret_once(path, key.private_bytes_raw()):
            return cls._load(path)  # another daemon created it first: its key
        return cls(key)

    @classmethod
    def _load(cls, path: Path) -> SiteKeys:
        st = os.lstat(path)
        if not stat.S_ISREG(st.st_mode):
            raise SecAggError(f"secure-aggregation key {path} is not a regular file")
        if st.st_mode & 0o077:
            raise SecAggError(
                f"secure-aggregation key {path} has mode {stat.S_IMODE(st.st_mode):04o}; "
                "it must be readable by its owner only (chmod 600)"
            )
        if st.st_size != KEY_BYTES:
            raise SecAggError(
                f"secure-aggregation key {path} holds {st.st_size} bytes; a raw X25519 "
                f"private key is {KEY_BYTES} (remove the file to make a new key)"
            )
        return cls(X25519PrivateKey.from_private_bytes(path.read_bytes()))

    def public_bytes(self) -> bytes:
        return self._public

    def _shared(self, their_public: bytes) -> bytes:
        if not isinstance(their_public, bytes) or len(their_public) != KEY_BYTES:
            raise SecAggError(f"a peer's X25519 public key must be {KEY_BYTES} bytes")
        if their_public == self._public:
            raise SecAggError("a peer's public key equals this site's own: no pair with itself")
        try:
            shared = self._private.exchange(X25519PublicKey.from_public_bytes(their_public))
        except ValueError as e:  # OpenSSL refuses the all-zero secret of a low-order point
            raise SecAggError(f"a peer's X25519 public key is a low-order point: {e}") from e
        if shared == bytes(KEY_BYTES):
            raise SecAggError("a peer's X25519 public key is a low-order point")
        return shared

    def pair_seed(self, their_public: bytes, context: bytes) -> bytes:
        """The mask seed of this site and the peer: the same seen from either end."""
        return _hkdf(self._shared(their_public), _INFO_PAIR + context)

    def share_key(self, their_public: bytes, context: bytes) -> bytes:
        """The AES-256-GCM key for shares between this site and the peer (both ways)."""
        return _hkdf(self._shared(their_public), _INFO_SHARE_KEY + context)

    def self_seed(self, context: bytes) -> bytes:
        """This round's self-mask seed b_u: the secret the site Shamir-shares."""
        return _hkdf(self._raw, _INFO_SELF + context)

    def dealing_seed(self, context: bytes) -> bytes:
        """The seed of ``split``'s coefficients: a restarted site deals the same shares."""
        return _hkdf(self._raw, _INFO_DEALING + context)


def pair_sign(me: str, peer: str) -> int:
    """+1 if this site adds the pair's mask (it sorts first), -1 if it subtracts it."""
    if me == peer:
        raise SecAggError(f"site {me!r} cannot pair with itself")
    return 1 if me < peer else -1


# ---------------------------------------------------------------------------- masks


def _stream(seed: bytes, start: int) -> CipherContext:
    """A ChaCha20 keystream positioned at mask element ``start``."""
    nonce = int(start // 16).to_bytes(4, "little") + bytes(12)
    enc = Cipher(algorithms.ChaCha20(seed, nonce), mode=None).encryptor()
    if start % 16:
        enc.update(_ZEROS[: 4 * int(start % 16)])  # the rest of the block continues the stream
    return enc


def _check_span(start: int, n: int) -> None:
    ok = isinstance(start, int | np.integer) and not isinstance(start, bool)
    if not ok or start < 0 or start + n > MAX_MASK_ELEMENTS:
        raise ValueError(
            f"mask span [{start}, {start}+{n}) is out of range: start must be an int >= 0 "
            f"and the span end at most {MAX_MASK_ELEMENTS}"
        )


def _check_u32(arr: np.ndarray, what: str, n: int | None = None, *, out: bool = False) -> None:
    if not isinstance(arr, np.ndarray) or arr.dtype != np.uint32 or arr.ndim != 1:
        raise ValueError(f"{what} must be a 1-D uint32 numpy array, got {arr!r:.60}")
    if not arr.flags.c_contiguous:
        raise ValueError(f"{what} must be C-contiguous (a view: it is written through bytes)")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{what} holds {arr.shape[0]} elements; it must match the block's {n}")
    if out and not arr.flags.writeable:
        raise ValueError(f"{what} must be writeable")


def _seeds_signs(pairs: Sequence[tuple[bytes, int]], what: str) -> list[tuple[bytes, int]]:
    for seed, sign in pairs:
        _check_seed(seed, f"a {what} seed")
        if sign not in (1, -1):
            raise ValueError(f"a {what} sign must be +1 or -1, got {sign!r}")
    return list(pairs)


def _apply(out: np.ndarray, start: int, terms: Sequence[tuple[bytes, int]]) -> None:
    """``out += sum(sign * PRG(seed)[start:start+len(out)])`` mod 2^32, chunk by chunk."""
    if not terms:
        return
    streams = [(_stream(seed, start), sign) for seed, sign in terms]
    scratch = np.empty(min(_CHUNK, out.shape[0]), dtype=np.uint32)
    for lo in range(0, out.shape[0], _CHUNK):
        part = out[lo : lo + _CHUNK]
        ks = scratch[: part.shape[0]]
        view = memoryview(ks).cast("B")
        for enc, sign in streams:
            enc.update_into(_ZEROS[: view.nbytes], view)
            (np.add if sign > 0 else np.subtract)(part, ks, out=part)


def prg_into(seed: bytes, start: int, out_u32: np.ndarray) -> None:
    """Mask elements ``[start, start+len(out))`` of ``seed``'s stream into ``out``.

    Element i is keystream bytes ``4i..4i+4`` little-endian, so any ``start`` gives the
    slice of one long expansion (the nonce's counter is ``start // 16``).
    """
    _check_seed(seed, "a mask seed")
    _check_u32(out_u32, "out_u32", out=True)
    _check_span(start, out_u32.shape[0])
    enc, view = _stream(seed, start), memoryview(out_u32).cast("B")
    for lo in range(0, view.nbytes, len(_ZEROS)):
        part = view[lo : lo + len(_ZEROS)]
        enc.update_into(_ZEROS[: part.nbytes], part)


def mask_block(
    values_f32: np.ndarray,
    start: int,
    fp: FixedPoint,
    weight: float,
    self_seed: bytes,
    peers: Sequence[tuple[bytes, int]],
    out_u32: np.ndarray,
) -> int:
    """A site's masked upload of one block, in ``out_u32``; returns the clipped count.

    ``start`` is the block's first element in the whole flat vector, and ``peers`` is
    every other site of the roster as ``(pair_seed, pair_sign)``.
    """
    _check_seed(self_seed, "self_seed")
    terms = [(self_seed, 1), *_seeds_signs(peers, "peer")]
    _check_u32(out_u32, "out_u32", out=True)
    _check_span(start, out_u32.shape[0])
    clipped = fp.encode(values_f32, weight, out_u32)
    _apply(out_u32, start, terms)
    return clipped


def unmask_block(
    sum_u32: np.ndarray,
    start: int,
    self_seeds: Sequence[bytes],
    corrections: Sequence[tuple[bytes, int]],
    out_u32: np.ndarray,
) -> None:
    """The server's plain encoded sum of one block, from the sum of the masked uploads.

    ``self_seeds`` are the reconstructed b_u of every site whose upload is in the sum;
    ``corrections`` are the pairwise terms ``(s_vd, sign_vd)`` that surviving sites v
    applied for dropped peers d, exactly as v applied them. ``out_u32`` may be ``sum_u32``.
    """
    _check_u32(sum_u32, "sum_u32")
    _check_u32(out_u32, "out_u32", sum_u32.shape[0], out=True)
    _check_span(start, sum_u32.shape[0])
    for s in self_seeds:
        _check_seed(s, "a self seed")
    terms = [(s, -1) for s in self_seeds]
    terms += [(seed, -sign) for seed, sign in _seeds_signs(corrections, "correction")]
    if out_u32 is not sum_u32:
        np.copyto(out_u32, sum_u32)
    _apply(out_u32, start, terms)


def add_into(acc_u32: np.ndarray, block_u32: np.ndarray) -> None:
    """``acc += block`` mod 2^32: the server's running sum of masked uploads."""
    _check_u32(acc_u32, "acc_u32", out=True)
    _check_u32(block_u32, "block_u32", acc_u32.shape[0])
    np.add(acc_u32, block_u32, out=acc_u32)


# ---------------------------------------------------------------------------- fixed point

_LIMIT = 2**31


@dataclass(frozen=True)
class FixedPoint:
    """Weighted deltas as int32 two's complement in uint32, ``round(x * scale)``.

    A site clips its delta to ``[-max_abs, max_abs]`` before weighting, so with a
    round's weights summing to at most 1 the exact sum lies within ``max_abs`` and the
    sum of K roundings within ``max_abs * scale + K / 2``: that is what ``choose`` keeps
    under 2^31. (Clipping ``weight * delta`` instead would let K inputs reach
    ``K * max_abs``.)
    """

    bits: int
    scale: float
    max_abs: float

    def __post_init__(self) -> None:
        if self.bits != 32:
            raise ValueError(f"FixedPoint bits={self.bits}: only 32 (masks over Z_2^32)")
        if not (math.isfinite(self.max_abs) and self.max_abs > 0):
            raise ValueError(f"FixedPoint max_abs={self.max_abs}: must be finite and > 0")
        m, _ = math.frexp(self.scale) if math.isfinite(self.scale) else (0.0, 0)
        if not (self.scale >= 1 and m == 0.5):
            raise ValueError(f"FixedPoint scale={self.scale}: must be a finite power of 2 >= 1")
        if self.max_sites < 1:
            raise ValueError(
                f"FixedPoint max_abs={self.max_abs} with scale={self.scale} overflows int32 "
                "for even one site: max_abs * scale + 1/2 must be < 2^31"
            )

    @classmethod
    def choose(cls, max_abs: float, num_sites: int) -> FixedPoint:
        """The finest power-of-2 scale at which ``num_sites`` inputs cannot overflow."""
        if not (isinstance(max_abs, int | float) and math.isfinite(max_abs) and max_abs > 0):
            raise ValueError(f"max_abs={max_abs!r}: must be a finite number > 0")
        if not isinstance(num_sites, int) or num_sites < 1:
            raise ValueError(f"num_sites={num_sites!r}: must be an int >= 1")
        room = Fraction(_LIMIT) - Fraction(num_sites, 2)
        if room <= 0 or Fraction(max_abs) >= room:
            raise ValueError(
                f"max_abs={max_abs} with {num_sites} sites leaves no scale >= 1: "
                f"max_abs + num_sites/2 must be < 2^31"
            )
        e = 31 - math.frexp(max_abs)[1]  # within 1 of the answer; exact below
        while Fraction(max_abs) * Fraction(2) ** e < room:
            e += 1
        while Fraction(max_abs) * Fraction(2) ** e >= room:
            e -= 1
        if e > 1000:  # max_abs below about 1e-292: 2^e is no longer a usable float
            raise ValueError(f"max_abs={max_abs}: too small, its scale 2^{e} overflows a float")
        return cls(bits=32, scale=math.ldexp(1.0, e), max_abs=float(max_abs))

    @property
    def step(self) -> float:
        """One site's quantization step; a decoded sum is within ``K * step / 2``."""
        return 1.0 / self.scale

    @property
    def max_sites(self) -> int:
        """The most inputs whose sum cannot overflow: ``max_abs*scale + K/2 < 2^31``."""
        room = (Fraction(_LIMIT) - Fraction(self.max_abs) * Fraction(self.scale)) * 2
        return max(0, math.ceil(room) - 1)

    def encode(self, values_f32: np.ndarray, weight: float, out_u32: np.ndarray) -> int:
        """``round(weight * clip(values) * scale)`` into ``out_u32``; the clipped count."""
        if values_f32.dtype != np.float32 or values_f32.ndim != 1:
            raise ValueError(f"values must be a 1-D float32 array, got {values_f32.dtype}")
        _check_u32(out_u32, "out_u32", values_f32.shape[0], out=True)
        if not (math.isfinite(weight) and 0 < weight <= 1):
            raise ValueError(f"weight={weight}: must be in (0, 1]")
        clipped = 0
        out_i32 = out_u32.view(np.int32)
        # float64 per chunk: x = w * delta must not lose the step to float32 rounding.
        for lo in range(0, values_f32.shape[0], _CHUNK):
            x = values_f32[lo : lo + _CHUNK].astype(np.float64)
            if np.isnan(x).any():
                raise ValueError(
                    f"values hold {int(np.isnan(x).sum())} NaN in elements [{lo}, "
                    f"{lo + x.shape[0]}): a NaN delta cannot be encoded (training diverged?)"
                )
            clipped += int(np.count_nonzero(np.abs(x) > self.max_abs))
            np.clip(x, -self.max_abs, self.max_abs, out=x)
            x *= weight * self.scale
            np.rint(x, out=x)
            out_i32[lo : lo + _CHUNK] = x  # |x| < 2^31: exact
        return clipped

    def decode(self, sum_u32: np.ndarray) -> np.ndarray:
        """The float32 sum ``int32(sum) / scale`` of an unmasked block."""
        _check_u32(sum_u32, "sum_u32")
        return (sum_u32.view(np.int32) / self.scale).astype(np.float32)


# ---------------------------------------------------------------------------- Shamir


@dataclass(frozen=True)
class Share:
    """One point ``(x, f(x))`` of a dealer's polynomial; ``y`` is 66 bytes big-endian."""

    x: int
    y: bytes

    def __post_init__(self) -> None:
        if not isinstance(self.x, int) or not 1 <= self.x <= MAX_SHARES:
            raise SecAggError(f"share x={self.x!r}: must be an int in [1, {MAX_SHARES}]")
        if not isinstance(self.y, bytes) or len(self.y) != SHARE_Y_BYTES:
            raise SecAggError(f"share y must be {SHARE_Y_BYTES} bytes")
        if int.from_bytes(self.y, "big") >= PRIME:
            raise SecAggError("share y is not below p = 2^521 - 1")


def split(secret: bytes, n: int, t: int, seed: bytes) -> list[Share]:
    """``n`` shares (x = 1..n) of which any ``t`` reconstruct the 32-byte ``secret``.

    The coefficients are HKDF of (seed, secret, n, t): a restarted site deals the same
    shares, and two dealings of different secrets or thresholds share no coefficient.
    """
    _check_seed(secret, "a Shamir secret")
    _check_seed(seed, "a Shamir dealing seed")
    if not isinstance(n, int) or not 1 <= n <= MAX_SHARES:
        raise ValueError(f"n={n!r}: must be an int in [1, {MAX_SHARES}]")
    if not isinstance(t, int) or not 1 <= t <= n:
        raise ValueError(f"t={t!r}: must be an int in [1, n={n}]")
    ikm = bytes(seed) + bytes(secret)
    tag = _INFO_COEFF + n.to_bytes(4, "big") + t.to_bytes(4, "big")
    coeffs = [int.from_bytes(secret, "big")]
    for i in range(1, t):
        raw = _hkdf(ikm, tag + i.to_bytes(4, "big"), _COEFF_BYTES)
        coeffs.append(int.from_bytes(raw, "big") % PRIME)
    shares = []
    for x in range(1, n + 1):
        y = 0
        for c in reversed(coeffs):  # Horner
            y = (y * x + c) % PRIME
        shares.append(Share(x, y.to_bytes(SHARE_Y_BYTES, "big")))
    return shares


def reconstruct(shares: Sequence[Share], t: int) -> bytes:
    """The secret from the first ``t`` shares (Lagrange at 0).

    A wrong share gives a wrong secret, usually refused as >= 2^256, but not always:
    check every share against its dealer's commitment first.
    """
    if not isinstance(t, int) or t < 1:
        raise ValueError(f"t={t!r}: must be an int >= 1")
    if len(shares) < t:
        raise SecAggError(f"{len(shares)} shares cannot reconstruct a {t}-of-n secret")
    xs = [s.x for s in shares]
    if len(set(xs)) != len(xs):
        raise SecAggError(f"duplicate share x among {sorted(xs)}")
    used = shares[:t]
    secret = 0
    for j, sj in enumerate(used):
        num, den = 1, 1
        for m, sm in enumerate(used):
            if m != j:
                num = num * sm.x % PRIME
                den = den * (sm.x - sj.x) % PRIME
        secret = (secret + int.from_bytes(sj.y, "big") * num * pow(den, -1, PRIME)) % PRIME
    if secret >= 2**256:
        raise SecAggError("the shares reconstruct no 32-byte secret: at least one is wrong")
    return secret.to_bytes(SEED_BYTES, "big")


def commit(context: bytes, dealer: str, share: Share) -> bytes:
    """SHA-256 commitment to a dealer's share, published in the clear with its upload.

    Hiding because y is uniform in GF(p) to anyone holding fewer than t shares.
    """
    return hashlib.sha256(
        _DOM_COMMIT_SHARE
        + _lp(context)
        + _lp(dealer.encode())
        + share.x.to_bytes(4, "big")
        + share.y
    ).digest()


def commit_secret(context: bytes, dealer: str, secret: bytes) -> bytes:
    """SHA-256 commitment to a dealer's self seed b_u (256 random bits: hiding)."""
    _check_seed(secret, "a committed secret")
    return hashlib.sha256(
        _DOM_COMMIT_SECRET + _lp(context) + _lp(dealer.encode()) + bytes(secret)
    ).digest()


# ---------------------------------------------------------------------------- transport


def _share_aad(context: bytes, dealer: str, recipient: str, x: int) -> bytes:
    return (
        _DOM_SHARE_AAD
        + _lp(context)
        + _lp(dealer.encode())
        + _lp(recipient.encode())
        + x.to_bytes(4, "big")
    )


def encrypt_share(key: bytes, context: bytes, dealer: str, recipient: str, share: Share) -> bytes:
    """``nonce | AES-256-GCM(x | y)``: always ``SHARE_CIPHERTEXT_BYTES`` bytes."""
    _check_seed(key, "a share key")
    nonce = os.urandom(_NONCE_BYTES)
    plain = share.x.to_bytes(4, "big") + share.y
    aad = _share_aad(context, dealer, recipient, share.x)
    return nonce + AESGCM(key).encrypt(nonce, plain, aad)


def decrypt_share(
    key: bytes, context: bytes, dealer: str, recipient: str, x: int, blob: bytes
) -> Share:
    """The share ``dealer`` sent ``recipient`` at point ``x``; SecAggError if it was not."""
    _check_seed(key, "a share key")
    if not isinstance(blob, bytes) or len(blob) != SHARE_CIPHERTEXT_BYTES:
        got = len(blob) if isinstance(blob, bytes) else type(blob).__name__
        raise SecAggError(f"an encrypted share is {SHARE_CIPHERTEXT_BYTES} bytes, got {got}")
    if not isinstance(x, int) or not 1 <= x <= MAX_SHARES:
        raise SecAggError(f"share x={x!r}: must be an int in [1, {MAX_SHARES}]")
    nonce, body = blob[:_NONCE_BYTES], blob[_NONCE_BYTES:]
    try:
        plain = AESGCM(key).decrypt(nonce, body, _share_aad(context, dealer, recipient, x))
    except InvalidTag as e:
        raise SecAggError(
            f"the share from {dealer!r} to {recipient!r} does not authenticate: tampered, "
            "for another recipient or round, or under another key"
        ) from e
    if int.from_bytes(plain[:4], "big") != x:
        raise SecAggError(f"the share from {dealer!r} claims another x than {x}")
    return Share(x, plain[4:])
