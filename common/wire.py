"""Mapping between the protobuf enums of dvla.v1 and the codec's plain names."""

from __future__ import annotations

from dvla.common.codec import Compression, StreamFormat
from dvla.common.config import UPLOAD_WINDOW_BYTES
from dvla.common.peer_text import echo
from dvla.common.round_config import ConfigValue, check_round_config
from dvla.common.shard import (
    MAX_FEATURE_NAME_CHARS,
    MAX_FEATURE_RANK,
    MAX_FEATURES,
    ShardDeclaration,
)
from dvla.common.streams import wire_itemsize
from dvla.v1 import federation_pb2 as pb

DTYPE_TO_PB = {
    "float32": pb.DTYPE_FLOAT32,
    "bfloat16": pb.DTYPE_BFLOAT16,
    "float16": pb.DTYPE_FLOAT16,
    "uint8": pb.DTYPE_UINT8,
}
DTYPE_FROM_PB = {v: k for k, v in DTYPE_TO_PB.items()}
COMPRESSION_TO_PB: dict[Compression, int] = {
    "none": pb.COMPRESSION_NONE,
    "zstd": pb.COMPRESSION_ZSTD,
    "zstd_byte_shuffle": pb.COMPRESSION_ZSTD_BYTE_SHUFFLE,
}
COMPRESSION_FROM_PB: dict[int, Compression] = {v: k for k, v in COMPRESSION_TO_PB.items()}

# Chunks stay under the contract's 8 MiB message bound; the limit leaves room for the
# message envelope around a frame of the largest allowed chunk.
MAX_MESSAGE_BYTES = 8 * 1024 * 1024
# Trailing-metadata key of a refusal's stable reason label ("round_closed", ...).
REASON_KEY = "dvla-reason"
GRPC_OPTIONS = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
]
# Sites send keepalive pings every 30 s on long polls; the server must not count them as
# abuse (gRPC's default refuses pings more often than every 5 minutes), but a peer that
# pings faster than every 10 s is told off twice and then disconnected (GOAWAY). The
# server pings too, so a peer that vanished frees its streams within a minute and a half.
# A connection that never finishes its TLS and HTTP/2 handshake is closed after 10 s, and
# one connection carries at most 100 concurrent calls: an honest site uses 3, but channels
# of one process share a connection (gRPC's subchannel pool), and a client that opens more
# streams than the limit before it reads the server's SETTINGS gets them refused.
# Each upload stream may run 4 MiB ahead of what the server has read (its HTTP/2
# window), fixed instead of grown by gRPC's bandwidth-delay probe: a CPU-bound server
# reads slower than its sites send, and at 32 sites the probed windows took the server
# to a peak RSS of 625 MB beside a 38 MB master (fixed windows of 64 KiB: 388 MB, 4 MiB:
# 478 MB, 8 MiB: 594 MB; one run each; later runs with 4 MiB gave 516-662 MB, with the
# load of the moment). 4 MiB nearly covers a 1 Gbit/s link at 40 ms RTT
# (bench/link_round.py: round 0.64 s, probed 0.76 s, 64 KiB windows 1.27 s).
# The window is the experiment's transfer.upload_window_bytes: a link at a larger
# bandwidth-delay product needs more (bench/link_round.py: at 1 Gbit/s and 40 ms RTT,
# 4 MiB windows gave uploads of 0.24 s for 13.4 MB, 8 MiB 0.20 s, 16 MiB 0.19 s).
# Unset, the server sizes it from its memory: 32 MiB shared by the experiment's sites,
# 1-16 MiB each (common/link_sizing.upload_window_for), so 2 sites get 16 MiB and 32
# sites 1 MiB (peak RSS 540-642 MB over the master in 5 runs, 4 MiB: 631-700 MB).


def server_options(upload_window_bytes: int = UPLOAD_WINDOW_BYTES) -> list[tuple[str, int]]:
    return [
        *GRPC_OPTIONS,
        ("grpc.http2.bdp_probe", 0),
        ("grpc.http2.lookahead_bytes", upload_window_bytes),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
        ("grpc.http2.max_ping_strikes", 2),
        ("grpc.keepalive_time_ms", 60_000),
        ("grpc.keepalive_timeout_ms", 20_000),
        ("grpc.server_handshake_timeout_ms", 10_000),
        ("grpc.max_concurrent_streams", 100),
    ]


SERVER_OPTIONS = server_options()


# A site rides out a server restart: gRPC's default reconnect backoff grows to 120 s,
# which would leave a site idle long after its server is back.
def client_channel_options(download_window_bytes: int | None = None) -> list[tuple[str, int]]:
    """A site's channel options; ``download_window_bytes``: the experiment's
    transfer.download_window_bytes (None: gRPC's bandwidth-delay probe sizes the window)."""
    window = (
        []
        if download_window_bytes is None
        else [("grpc.http2.bdp_probe", 0), ("grpc.http2.lookahead_bytes", download_window_bytes)]
    )
    return [
        *GRPC_OPTIONS,
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 2000),
        ("grpc.keepalive_time_ms", 30_000),
        ("grpc.keepalive_timeout_ms", 10_000),
        *window,
    ]


CLIENT_CHANNEL_OPTIONS = client_channel_options()


def header_to_pb(fmt: StreamFormat, wire_dtype: str, sha256: bytes) -> pb.StreamHeader:
    return pb.StreamHeader(
        wire_dtype=DTYPE_TO_PB[wire_dtype],
        compression=COMPRESSION_TO_PB[fmt.compression],
        chunk_size_bytes=fmt.chunk_size,
        total_raw_bytes=fmt.total_raw_bytes,
        num_chunks=fmt.num_chunks,
        sha256=sha256,
    )


def format_from_pb(h: pb.StreamHeader) -> tuple[StreamFormat, str]:
    """The StreamFormat and wire dtype a header describes (ValueError when invalid)."""
    if h.wire_dtype not in DTYPE_FROM_PB or h.compression not in COMPRESSION_FROM_PB:
        raise ValueError("stream header has an unknown wire dtype or compression")
    dtype = DTYPE_FROM_PB[h.wire_dtype]
    fmt = StreamFormat(
        COMPRESSION_FROM_PB[h.compression],
        h.chunk_size_bytes,
        wire_itemsize(dtype),
        h.total_raw_bytes,
    )
    return fmt, dtype


def round_config_to_pb(config: dict[str, ConfigValue]) -> dict[str, pb.ConfigValue]:
    out = {}
    for key, value in config.items():
        if isinstance(value, str):
            out[key] = pb.ConfigValue(string_value=value)
        elif isinstance(value, int):
            out[key] = pb.ConfigValue(int_value=value)
        else:
            out[key] = pb.ConfigValue(double_value=value)
    return out


def round_config_from_pb(plan: pb.RoundPlan, strategy: str | None = None) -> dict[str, ConfigValue]:
    """A plan's round configuration, checked (ValueError for a key that strategy
    ``strategy``, or with None every installed one, does not declare). A plan of a server
    of the previous version carries only proximal_mu."""
    if not plan.config:
        return {"proximal_mu": plan.proximal_mu} if plan.proximal_mu else {}
    raw: dict[str, object] = {}
    for key, v in plan.config.items():
        which = v.WhichOneof("value")
        if which is None:
            raise ValueError(f"round configuration {key!r} has no value")
        raw[key] = getattr(v, which)
    return check_round_config(raw, strategy)


def shard_to_pb(shard: ShardDeclaration) -> pb.ShardSpec:
    return pb.ShardSpec(
        episodes_sha256=shard.episodes_sha256,
        num_episodes=shard.num_episodes,
        num_frames=shard.num_frames,
        features=[pb.FeatureSpec(name=k, shape=list(v)) for k, v in shard.features.items()],
    )


def shard_from_pb(spec: pb.ShardSpec) -> ShardDeclaration:
    """A peer's declared shard, bounded (ValueError names what is out of bounds)."""
    if len(spec.features) > MAX_FEATURES:
        raise ValueError(f"shard declares {len(spec.features)} features; at most {MAX_FEATURES}")
    features: dict[str, tuple[int, ...]] = {}
    for f in spec.features:
        if not 0 < len(f.name) <= MAX_FEATURE_NAME_CHARS or not f.name.isprintable():
            raise ValueError(
                f"feature name {echo(f.name)} is not 1-{MAX_FEATURE_NAME_CHARS} printable "
                "characters"
            )
        if len(f.shape) > MAX_FEATURE_RANK or any(d < 0 for d in f.shape):
            raise ValueError(
                f"feature {f.name!r} has shape {list(f.shape)[:16]}; at most "
                f"{MAX_FEATURE_RANK} non-negative dimensions"
            )
        features[f.name] = tuple(f.shape)
    if len(spec.episodes_sha256) != 64:
        raise ValueError("shard episodes_sha256 is not a 64-character hex SHA-256")
    return ShardDeclaration(spec.episodes_sha256, spec.num_episodes, spec.num_frames, features)
