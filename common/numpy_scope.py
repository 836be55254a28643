"""The numpy backend's scope, known from the experiment alone (no site needed).

Every site of a numpy experiment starts from the same seeded tensors, so the server
derives the manifest and the initial stream digest itself: the experiment, not the first
site to register, defines the scope (issue 13). Generation is streamed block by block:
numpy's Generator draws sequentially, so ``standard_normal(a)`` then ``standard_normal(b)``
is ``standard_normal(a + b)``, and the digest never holds more than one chunk, whatever the
scope's size (a 3.35 B-parameter bench scope costs the server one chunk, not 13 GB).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import numpy as np

from dvla.common.codec import StreamDigest
from dvla.common.config import NumpyBackendConfig
from dvla.common.tensors import Manifest, TensorSpec

_BLOCK = 1 << 20  # elements drawn at a time while digesting


def tensor_name(i: int) -> str:
    return f"t{i:03d}"


def scope_manifest(cfg: NumpyBackendConfig) -> Manifest:
    return Manifest.of(
        TensorSpec(tensor_name(i), tuple(shape), "float32") for i, shape in enumerate(cfg.shapes)
    )


def initial_scope(cfg: NumpyBackendConfig) -> dict[str, np.ndarray]:
    """Every site starts from this (seeded by the config only, not the site)."""
    rng = np.random.default_rng(cfg.seed)
    return {
        tensor_name(i): rng.standard_normal(shape, dtype=np.float32)
        for i, shape in enumerate(cfg.shapes)
    }


def initial_blocks(cfg: NumpyBackendConfig) -> Iterator[np.ndarray]:
    """The flat float32 initial scope, drawn one block (at most 1 Mi elements) at a time."""
    rng = np.random.default_rng(cfg.seed)
    for spec in scope_manifest(cfg).tensors:
        left = spec.numel
        while left:
            n = min(left, _BLOCK)
            yield rng.standard_normal(n, dtype=np.float32)
            left -= n


def _zeros(n: int) -> Iterator[np.ndarray]:
    while n:
        yield np.zeros(min(n, _BLOCK), dtype=np.float32)
        n -= min(n, _BLOCK)


def initial_digest(cfg: NumpyBackendConfig, chunk_size: int, zeros: int = 0) -> str:
    """stream_digest of the flat float32 initial scope, followed by ``zeros`` zero
    elements (the tensors a strategy adds to the scope), computed one chunk at a time."""
    digest = StreamDigest()
    chunk = bytearray(chunk_size)
    fill = 0
    total = 0
    for block in itertools.chain(initial_blocks(cfg), _zeros(zeros)):
        data = memoryview(block).cast("B")
        total += len(data)
        while len(data):
            n = min(chunk_size - fill, len(data))
            chunk[fill : fill + n] = data[:n]
            fill += n
            data = data[n:]
            if fill == chunk_size:
                digest.update(chunk)
                fill = 0
    if fill or not total:  # the last, shorter chunk; an empty stream is one empty chunk
        digest.update(memoryview(chunk)[:fill])
    return digest.hexdigest()
