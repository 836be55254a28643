"""What an upload must satisfy before its first chunk is read.

The rules read the round state (``server/rounds.py``), which the federation holds and
passes in under its lock; this module does not import the federation.
"""

from __future__ import annotations

import math

from dvla.common.codec import StreamFormat
from dvla.common.peer_text import echo
from dvla.common.streams import StreamKind, StreamSettings, scope_format, wire_dtype_of
from dvla.server.rounds import RoundState
from dvla.server.sites import FederationError
from dvla.server.uploads import UploadRecord

MAX_SAMPLES = 10**12  # more frames than any robot dataset holds: a bogus weight
MAX_METRICS = 32
MAX_METRIC_NAME = 64


def _bad(reason: str, msg: str) -> FederationError:
    return FederationError("INVALID_ARGUMENT", reason, msg)


def check_sample_count(num_samples: int, num_episodes: int) -> None:
    if not 0 < num_samples <= MAX_SAMPLES:
        raise _bad("bad_sample_count", f"num_samples {num_samples} is outside 1..{MAX_SAMPLES}")
    if not 0 <= num_episodes <= MAX_SAMPLES:
        raise _bad("bad_sample_count", f"num_episodes {num_episodes} is outside 0..{MAX_SAMPLES}")


def check_metrics(metrics: dict[str, float]) -> None:
    if len(metrics) > MAX_METRICS:
        raise _bad("bad_metadata", f"{len(metrics)} metrics sent; at most {MAX_METRICS}")
    for k, v in metrics.items():
        if not k or len(k) > MAX_METRIC_NAME or not k.replace("_", "").isalnum():
            raise _bad(
                "bad_metadata",
                f"metric name {echo(k)} is not 1-{MAX_METRIC_NAME} "
                "characters of letters, digits and '_'",
            )
        if not math.isfinite(v):
            raise _bad("bad_metadata", f"metric {k!r} is {v}; metrics must be finite")


def check_upload_open(
    state: RoundState,
    transfer: StreamSettings,
    site_id: str,
    round: int,
    kind: str,
    fmt: StreamFormat,
    wire_dtype: str,
    sha256: bytes,
) -> UploadRecord | None:
    """Raise FederationError for a refused upload; return the record of a replayed one
    (called under the federation's lock)."""
    if kind == "initial":
        if state.model is not None:
            raise FederationError(
                "FAILED_PRECONDITION",
                "initial_not_expected",
                "the federation already has its initial global model",
            )
        if state.bootstrap is None or state.bootstrap.site_id != site_id:
            raise FederationError(
                "PERMISSION_DENIED",
                "not_selected",
                f"site {site_id!r} was not asked for the initial scope",
            )
        if sha256.hex() != state.bootstrap.initial_sha256:
            raise FederationError(
                "FAILED_PRECONDITION",
                "initial_mismatch",
                "the initial upload's stream digest differs from the initial digest the site "
                "registered with; upload the weights it registered",
            )
        stream: StreamKind = "initial"
    elif kind == "delta":
        r = state.open
        if r is None or round > r.number:
            raise FederationError(
                "ABORTED",
                "round_future",
                f"round {round} is not open yet (open: {r.number if r else 'none'})",
            )
        if round < r.number or r.closing:
            rec = r.uploads.get(site_id) if round == r.number else None
            if rec is None:
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "round_closed",
                    f"round {round} is closed; late uploads are dropped",
                )
        if site_id not in r.selected:
            raise FederationError(
                "PERMISSION_DENIED",
                "not_selected",
                f"site {site_id!r} is not sampled for round {round}",
            )
        rec = r.uploads.get(site_id)
        if rec is not None:
            if rec.sha256 == sha256.hex():
                return rec  # a replay: acknowledged, counted once
            raise FederationError(
                "ALREADY_EXISTS",
                "duplicate_upload",
                f"site {site_id!r} already has an accepted update for "
                f"round {round}; one update per site per round",
            )
        stream = "delta"
    else:
        raise _bad("bad_kind", f"payload kind {kind!r}; valid: initial, delta")
    want_dtype = wire_dtype_of(transfer, stream)
    if wire_dtype != want_dtype:
        raise _bad("wire_dtype", f"a {kind} upload travels as {want_dtype}, got {wire_dtype}")
    manifest, _ = state.scope()
    assert manifest is not None  # a site that may upload registered against a scope
    want = scope_format(transfer, manifest, stream)
    if fmt.total_raw_bytes != want.total_raw_bytes:
        raise _bad(
            "size_mismatch",
            f"upload of {fmt.total_raw_bytes} bytes; the scope is "
            f"{want.total_raw_bytes} bytes as {want_dtype}",
        )
    if fmt.chunk_size != want.chunk_size:
        raise _bad(
            "chunk_size", f"chunk size {fmt.chunk_size}; this experiment uses {want.chunk_size}"
        )
    # A delta may open without its digest (the site casts it while it sends it): the
    # trailer's digest is then the one the stream is checked against.
    if len(sha256) != 32 and not (kind == "delta" and not sha256):
        raise _bad(
            "bad_digest",
            "the stream digest must be 32 bytes (a SHA-256 hash list), "
            "or empty in a delta's open (the trailer then carries it)",
        )
    return None
