"""How big the transfer windows are when the experiment does not say (issue 30, item 1).

A stream moves at most one window per round trip, so a window under the path's
bandwidth-delay product (BDP) leaves the link idle part of each trip: at 1 Gbit/s and
40 ms RTT the BDP is 5 MB, and today's fixed 4 MiB upload window and gRPC's probe (slow to
grow over a round's burst) gave 1.36x "bytes + 1 RTT" in bench/link_round.py where 16 MiB
windows gave 1.13x. A window over the BDP costs memory at the receiver, though: the
server holds up to its window per open upload when it reads slower than the sites send
(at 32 sites on loopback, gRPC's probed windows took it to 625 MB beside a 38 MB master;
common/wire.py). So each window is sized within bounds:

- a site's download window (its own HTTP/2 receive window) from the path it measured:
  the smallest RTT of its unary calls and the rate of its last downloads, two BDPs
  rounded up to a power of two, between ``MIN_WINDOW_BYTES`` and ``MAX_WINDOW_BYTES``
  (``window_for_path``). The site re-dials with it (a channel's options are fixed when it
  is made; client/transport.py), only ever upwards, so a site re-dials at most twice.
- the server's upload window (one HTTP/2 setting for every connection, fixed when the
  server starts, before any site has measured anything) from its memory: a budget of
  ``UPLOAD_BUDGET_BYTES`` shared by the experiment's sites, between
  ``MIN_UPLOAD_WINDOW_BYTES`` and ``MAX_WINDOW_BYTES`` (``upload_window_for``). Two sites
  get 16 MiB each, 8 sites 4 MiB, from 32 sites on 1 MiB. At 32 sites on loopback (10 M,
  5 runs each) 1 MiB windows took the server's peak RSS to 540-642 MB over its master
  where 4 MiB gave 631-700 MB, with rounds no slower (3.8-4.3 s against 3.9-4.8 s).

- the chunk size (``transfer.chunk_size_bytes``) from the experiment's site count, when
  the experiment does not set it (``chunk_size_for``): every party cuts every stream the
  same way and the digests follow the cut, so the size is fixed by the config itself, not
  measured. A window bounds what waits in the transport, but gRPC reads each upload one
  whole message (one chunk) at a time, and the server holds the message each open upload
  is at: at 32 sites on loopback (10 M, 1 MiB windows) 4 MiB chunks took the server's peak
  RSS to 540-643 MB over its master (7 runs), 2 MiB chunks to 457-486 MB (5 runs), 1 MiB
  chunks to 373-388 MB (7 runs). Smaller chunks are more messages per byte: the 32-site
  round took 4.4-4.9 s with 1 MiB against 3.6-4.0 s with 4 MiB (3 runs each, in turn),
  a price paid for a bound that does not sit at the target's edge. At 16 sites 2 MiB chunks
  cost no time (1.40-1.59 s against 1.42-1.52 s) and 375-410 MB against 491-531 MB. Up to
  8 sites the chunk stays 4 MiB, 16 sites get 2 MiB, 32 or more 1 MiB.

Pure functions, no gRPC: tests/unit/test_transfer_sizing.py pins them.
"""

from __future__ import annotations

import math
from collections import deque

MiB = 1 << 20
# The smallest download window a site sizes: the former fixed upload window, which nearly
# covers 1 Gbit/s at 40 ms RTT (common/wire.py).
MIN_WINDOW_BYTES = 4 * MiB
# The largest: two BDPs of 1 Gbit/s at 40 ms (10 MB), rounded up. Past it the link is
# rarely the bottleneck on a 2-core site (the decode is), and the server holds up to
# this much per download it sends behind a slow reader.
MAX_WINDOW_BYTES = 16 * MiB
# What the server lets all open uploads buffer together beyond what it has read, and the
# least it gives one upload: a stream still moves one whole message per read (gRPC
# widens the window to the message being read), so a small window costs overlap, not
# correctness; 1 MiB covers 200 Mbit/s at 40 ms RTT per site.
UPLOAD_BUDGET_BYTES = 32 * MiB
MIN_UPLOAD_WINDOW_BYTES = 1 * MiB
# The chunks all open uploads hold at once, and the bounds of the sized chunk size: 4 MiB,
# the chunk every experiment up to 8 sites keeps (a smaller one costs the loopback round
# per-chunk work), down to 1 MiB from 32 sites on.
CHUNK_BUDGET_BYTES = 32 * MiB
MIN_SIZED_CHUNK_BYTES = 1 * MiB
MAX_SIZED_CHUNK_BYTES = 4 * MiB
# Windows cover this many BDPs: one for the bytes in flight, one for the receiver's
# reads (gRPC hands over whole messages) and the probe's slack.
BDP_FACTOR = 2
# Downloads whose rates a site keeps (the largest wins: a download slowed by the
# server's encode or a busy core understates the link).
RATE_SAMPLES = 4


def _pow2_at_least(n: float) -> int:
    return 1 << max(0, math.ceil(math.log2(n))) if n > 1 else 1


def _check(value: float, name: str) -> None:
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} is {value!r}; valid: a finite number >= 0")


def _check_bounds(lo: int, hi: int) -> None:
    if not 0 < lo <= hi:
        raise ValueError(f"window bounds {lo}..{hi}; valid: 0 < min <= max")


def window_for_path(
    rtt_s: float,
    rate_bytes_per_s: float,
    lo: int = MIN_WINDOW_BYTES,
    hi: int = MAX_WINDOW_BYTES,
) -> int:
    """The window for a path of ``rtt_s`` round trip moving ``rate_bytes_per_s``:
    ``BDP_FACTOR`` bandwidth-delay products rounded up to a power of two, in
    ``[lo, hi]`` (1 Gbit/s at 40 ms: 16 MiB; 10 Gbit/s at 2 ms: 8 MiB; 100 Mbit/s at
    80 ms and loopback: ``lo``)."""
    _check(rtt_s, "rtt_s")
    _check(rate_bytes_per_s, "rate_bytes_per_s")
    _check_bounds(lo, hi)
    want = _pow2_at_least(BDP_FACTOR * rtt_s * rate_bytes_per_s)
    return min(hi, max(lo, want))


def upload_window_for(
    sites: int,
    budget: int = UPLOAD_BUDGET_BYTES,
    lo: int = MIN_UPLOAD_WINDOW_BYTES,
    hi: int = MAX_WINDOW_BYTES,
) -> int:
    """The server's upload window with ``sites`` uploading at once: the largest power of
    two whose ``sites`` windows fit in ``budget``, in ``[lo, hi]`` (2 sites: 16 MiB, 4:
    8 MiB, 8: 4 MiB, 32 or more: 1 MiB). Past ``budget / lo`` sites the total grows as
    ``lo`` per site."""
    if sites < 1:
        raise ValueError(f"sites is {sites}; valid: >= 1")
    _check_bounds(lo, hi)
    share = budget // sites
    fit = 1 << (share.bit_length() - 1) if share >= 1 else 1
    return min(hi, max(lo, fit))


def chunk_size_for(sites: int) -> int:
    """The chunk size of an experiment of ``sites`` sites that does not set one: the
    largest power of two whose ``sites`` chunks fit in ``CHUNK_BUDGET_BYTES``, in
    ``[MIN_SIZED_CHUNK_BYTES, MAX_SIZED_CHUNK_BYTES]`` (up to 8 sites: 4 MiB; 16: 2 MiB;
    32 or more: 1 MiB)."""
    return upload_window_for(
        sites, CHUNK_BUDGET_BYTES, MIN_SIZED_CHUNK_BYTES, MAX_SIZED_CHUNK_BYTES
    )


class PathMeter:
    """What a site learns of its path from calls it makes anyway: round trips of unary
    calls (the smallest of the recent ones: the others waited on the server) and the
    rate of its downloads' chunks after the first (the first waited on the encode)."""

    def __init__(self, samples: int = 16) -> None:
        self._rtts: deque[float] = deque(maxlen=samples)
        self._rates: deque[float] = deque(maxlen=RATE_SAMPLES)

    def round_trip(self, seconds: float) -> None:
        _check(seconds, "seconds")
        self._rtts.append(seconds)

    def download(self, nbytes: int, seconds: float) -> None:
        """A download moved ``nbytes`` in ``seconds`` (from its first chunk to its last)."""
        _check(nbytes, "nbytes")
        _check(seconds, "seconds")
        if seconds > 0 and nbytes > 0:
            self._rates.append(nbytes / seconds)

    @property
    def rtt_s(self) -> float | None:
        return min(self._rtts) if self._rtts else None

    @property
    def rate_bytes_per_s(self) -> float | None:
        return max(self._rates) if self._rates else None

    def window(self, lo: int = MIN_WINDOW_BYTES, hi: int = MAX_WINDOW_BYTES) -> int | None:
        """The download window this path calls for (None: nothing measured yet)."""
        rtt, rate = self.rtt_s, self.rate_bytes_per_s
        if rtt is None or rate is None:
            return None
        return window_for_path(rtt, rate, lo, hi)
