"""The initial scope digest of a site backend as built, kept in the site's state directory.

A site daemon takes the float32 digest of its scope when it is built: a full pass over
the scope (27 s at 1.62 B parameters). Under a push runtime a :class:`TaskSite` builds a
new daemon wherever it cannot keep one (a process per message, a keeper started again,
a worker that serves the site for the first time), and each took that pass again over
the very scope the last one hashed. A backend as built is a function of what built it:
the experiment (its config hash names the model, seed and scope), the site and its data,
and the personal files it loaded; its manifest and chunking say how it is hashed. Those,
with the first and last chunk of the scope itself (a checkpoint replaced under the same
path changes them), key the digest kept in ``STATE/initial_digest.json``. A scope that
rounds have written since it was built is never looked up here: its digest is taken.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from dvla.client.scope_stream import ScopeStream
from dvla.common.atomic import write_json_atomic

FILE = "initial_digest.json"


def cache_key(
    exp: Any, site_id: str, data: str | None, backend: Any, personal: tuple[Any, ...]
) -> str:
    """What the digest of ``backend`` as built depends on, hashed."""
    manifest = backend.manifest()
    stream = ScopeStream(manifest, backend, exp.transfer.chunk_size_bytes)
    parts = {
        "experiment": exp.config_hash(),
        "site": site_id,
        "data": data,
        "backend": backend.name,
        "manifest": manifest.digest(),
        "personal": [list(p) for p in personal],
        "chunk_size_bytes": stream.chunk_size,
    }
    h = hashlib.sha256(json.dumps(parts, sort_keys=True).encode())
    for seq in sorted({0, stream.f32_chunks - 1}):
        h.update(stream.f32_chunk(seq))
    return h.hexdigest()


def load(state_dir: Path, key: str) -> str | None:
    """The digest kept for ``key``; None when none is, or another backend's is."""
    try:
        kept = json.loads((Path(state_dir) / FILE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(kept, dict) or kept.get("key") != key:
        return None
    sha = kept.get("sha256")
    return sha if isinstance(sha, str) and len(sha) == 64 else None


def store(state_dir: Path, key: str, sha256: str) -> None:
    # Not fsynced: lost, it is taken again (one pass), never wrong.
    write_json_atomic(Path(state_dir) / FILE, {"key": key, "sha256": sha256}, durable=False)
