"""A refused request: counted under its stable reason, logged once, its message bounded.

The API (``server/api.py``) accounts for each refusal where it decides it, so every
carrier (gRPC, the push runtimes) counts and logs the same ones; the carrier only answers
with the code, the reason and :func:`status_message`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import structlog

from dvla.common.peer_text import clip
from dvla.server.metrics import ServerMetrics
from dvla.server.sites import FederationError

log = structlog.get_logger("dvla.server")

# A status message travels in the trailing metadata (gRPC refuses ~8 KB and more there):
# whatever a peer sent, what is echoed back stays well under that.
MAX_STATUS_CHARS = 1024


def status_message(err: FederationError) -> str:
    """What the peer is told of ``err``."""
    return str(err)[:MAX_STATUS_CHARS]


def count_refusal(metrics: ServerMetrics, err: FederationError, **kv: object) -> FederationError:
    """Count and log ``err`` (``kv``: the request's site, round); ``err``, to raise."""
    metrics.updates_rejected.labels(reason=err.reason).inc()
    kv = {k: clip(v) if isinstance(v, str) else v for k, v in kv.items()}
    log.warning(
        "request.rejected", reason=err.reason, code=err.code, error=status_message(err), **kv
    )
    return err


@contextlib.contextmanager
def refusing(metrics: ServerMetrics, **kv: object) -> Iterator[None]:
    """Count and log every FederationError raised in the block, and let it go on."""
    try:
        yield
    except FederationError as err:
        count_refusal(metrics, err, **kv)
        raise
