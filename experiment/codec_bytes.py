"""What each direction of a round moves per site under the experiment's codecs.

The upload is the site's delta under ``transfer.delta_codec``, the download the round's
global under ``transfer.broadcast_codec``. A lossy codec's stream is a whole number of
fixed-size records (common/delta_codecs.py), so its bytes follow from the scope's size
alone, exactly: ``codec.stream_bytes(numel)``; bfloat16 is 2 bytes an element. These are
the bytes before compression: zstd (``transfer.compression``) may shrink either stream
further, by an amount only the data decides, so that is measured per round in the run
(rounds.jsonl ``bytes_up_wire``, ``bytes_down_wire``), never estimated here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from dvla.common.config import ExperimentConfig

BF16_BYTES = 2
Direction = Literal["upload", "download"]
# The transfer.codec() kind each direction streams.
_KIND: dict[Direction, str] = {"upload": "delta", "download": "broadcast"}


@dataclass(frozen=True, slots=True)
class DirectionBytes:
    """One direction's bytes per site per round, before compression."""

    direction: Direction
    codec: str  # the codec as the config reads: "int8, block 256, error feedback", "bf16"
    numel: int  # scope elements the stream carries
    records: int | None  # a lossy codec's records; None on the 2-byte path
    record_bytes: int | None
    nbytes: int

    @property
    def arithmetic(self) -> str:
        """How ``nbytes`` follows from the scope: "14 records x 260 B"."""
        if self.records is None:
            return f"{BF16_BYTES} B x {self.numel:,} parameters"
        noun = "record" if self.records == 1 else "records"
        return f"{self.records:,} {noun} x {self.record_bytes} B"


def codec_name(exp: ExperimentConfig, direction: Direction) -> str:
    codec = exp.transfer.codec(_KIND[direction])
    if codec is not None:
        return str(codec.describe())
    cfg = exp.transfer.delta_codec if direction == "upload" else exp.transfer.broadcast_codec
    return str(cfg.name)


def codecs_label(exp: ExperimentConfig) -> str:
    """Both directions' codecs in one cell: "bf16", or "up int8, block 256; down bf16"."""
    up, down = codec_name(exp, "upload"), codec_name(exp, "download")
    return up if up == down else f"up {up}; down {down}"


def direction_bytes(exp: ExperimentConfig, numel: int) -> tuple[DirectionBytes, DirectionBytes]:
    """(upload, download) of a scope of ``numel`` elements under the experiment's codecs."""
    out = []
    directions: tuple[Direction, Direction] = ("upload", "download")
    for direction in directions:
        codec = exp.transfer.codec(_KIND[direction])
        name = codec_name(exp, direction)
        if codec is None:  # the lossless path streams bfloat16
            out.append(DirectionBytes(direction, name, numel, None, None, BF16_BYTES * numel))
        else:
            out.append(
                DirectionBytes(
                    direction,
                    name,
                    numel,
                    codec.records(numel),
                    codec.record_bytes,
                    codec.stream_bytes(numel),
                )
            )
    return out[0], out[1]


def compression_note(exp: ExperimentConfig) -> str:
    """What the raw bytes leave out: what zstd takes off, measured only by running."""
    if exp.transfer.compression == "none":
        return "transfer.compression: none, so no zstd; the run measures wire bytes per round"
    return "zstd may shrink each direction further; the run measures wire bytes per round"
