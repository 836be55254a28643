"""The masked stream of secure aggregation: a site's delta as masked words of Z_2^32.

Under ``privacy.secure_aggregation`` a site uploads ``round(w x delta x scale) + masks``
mod 2^32 (``common/secagg.py``), one little-endian 32-bit word per element, instead of
its bf16 delta. The stream is cut like a lossy codec's (``transfer.delta_codec``): fixed
records of ``block`` words, whole records per chunk, the last one padded, so the server
sizes, resumes and spools it with the machinery it has for codec streams, and a chunk
declares the codec (``secagg``) and its record count. Unlike a codec it has no decoder:
one masked input is uniform noise to whoever holds it, and only the sum of the round's
inputs, once the masks are taken off (``server/secagg.py``), decodes. Every word is
valid, so ``check`` refuses nothing (a site's influence is bounded by the field: a
decoded sum lies within +-2^31 / scale).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvla.common.delta_codecs import BlockCodec

MASKED_BLOCK = 64  # words per record: 256 bytes, four ChaCha20 blocks


@dataclass(frozen=True)
class MaskedCodec(BlockCodec):
    name: str = "secagg"
    block: int = MASKED_BLOCK
    error_feedback: bool = False

    @property
    def record_bytes(self) -> int:
        return 4 * self.block

    def describe(self) -> str:
        return "secure aggregation, masked 32-bit words"

    def encode(self, x: np.ndarray, out: np.ndarray) -> None:
        raise TypeError(
            "a masked stream is made by the site's secure-aggregation stage "
            "(client/secagg.py), which knows the round's masks; it has no plain encoder"
        )

    def decode(self, records: np.ndarray, out: np.ndarray) -> np.ndarray:
        raise TypeError(
            "one masked input decodes to nothing: the server unmasks the round's sum "
            "(server/secagg.py)"
        )

    def check(self, records: np.ndarray, first: int = 0) -> None:
        return None


MASKED = MaskedCodec()
