from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    DTYPE_FLOAT32: _ClassVar[DType]
    DTYPE_BFLOAT16: _ClassVar[DType]
    DTYPE_FLOAT16: _ClassVar[DType]
    DTYPE_UINT8: _ClassVar[DType]

class Compression(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    COMPRESSION_UNSPECIFIED: _ClassVar[Compression]
    COMPRESSION_NONE: _ClassVar[Compression]
    COMPRESSION_ZSTD: _ClassVar[Compression]
    COMPRESSION_ZSTD_BYTE_SHUFFLE: _ClassVar[Compression]

class PayloadKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PAYLOAD_KIND_UNSPECIFIED: _ClassVar[PayloadKind]
    PAYLOAD_KIND_INITIAL: _ClassVar[PayloadKind]
    PAYLOAD_KIND_DELTA: _ClassVar[PayloadKind]

class RoundAction(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ROUND_ACTION_UNSPECIFIED: _ClassVar[RoundAction]
    ROUND_ACTION_WAIT: _ClassVar[RoundAction]
    ROUND_ACTION_TRAIN: _ClassVar[RoundAction]
    ROUND_ACTION_DONE: _ClassVar[RoundAction]
    ROUND_ACTION_UPLOAD_INITIAL: _ClassVar[RoundAction]
    ROUND_ACTION_UNMASK: _ClassVar[RoundAction]
DTYPE_UNSPECIFIED: DType
DTYPE_FLOAT32: DType
DTYPE_BFLOAT16: DType
DTYPE_FLOAT16: DType
DTYPE_UINT8: DType
COMPRESSION_UNSPECIFIED: Compression
COMPRESSION_NONE: Compression
COMPRESSION_ZSTD: Compression
COMPRESSION_ZSTD_BYTE_SHUFFLE: Compression
PAYLOAD_KIND_UNSPECIFIED: PayloadKind
PAYLOAD_KIND_INITIAL: PayloadKind
PAYLOAD_KIND_DELTA: PayloadKind
ROUND_ACTION_UNSPECIFIED: RoundAction
ROUND_ACTION_WAIT: RoundAction
ROUND_ACTION_TRAIN: RoundAction
ROUND_ACTION_DONE: RoundAction
ROUND_ACTION_UPLOAD_INITIAL: RoundAction
ROUND_ACTION_UNMASK: RoundAction

class TensorSpec(_message.Message):
    __slots__ = ("name", "shape", "dtype")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: DType
    def __init__(self, name: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[DType, str]] = ...) -> None: ...

class Chunk(_message.Message):
    __slots__ = ("seq", "raw_offset_bytes", "raw_length_bytes", "frame", "raw_xxh3_64", "codec", "codec_block_size", "codec_scales")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    RAW_OFFSET_BYTES_FIELD_NUMBER: _ClassVar[int]
    RAW_LENGTH_BYTES_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    RAW_XXH3_64_FIELD_NUMBER: _ClassVar[int]
    CODEC_FIELD_NUMBER: _ClassVar[int]
    CODEC_BLOCK_SIZE_FIELD_NUMBER: _ClassVar[int]
    CODEC_SCALES_FIELD_NUMBER: _ClassVar[int]
    seq: int
    raw_offset_bytes: int
    raw_length_bytes: int
    frame: bytes
    raw_xxh3_64: int
    codec: str
    codec_block_size: int
    codec_scales: int
    def __init__(self, seq: _Optional[int] = ..., raw_offset_bytes: _Optional[int] = ..., raw_length_bytes: _Optional[int] = ..., frame: _Optional[bytes] = ..., raw_xxh3_64: _Optional[int] = ..., codec: _Optional[str] = ..., codec_block_size: _Optional[int] = ..., codec_scales: _Optional[int] = ...) -> None: ...

class StreamTrailer(_message.Message):
    __slots__ = ("num_chunks", "total_raw_bytes", "sha256")
    NUM_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_RAW_BYTES_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    num_chunks: int
    total_raw_bytes: int
    sha256: bytes
    def __init__(self, num_chunks: _Optional[int] = ..., total_raw_bytes: _Optional[int] = ..., sha256: _Optional[bytes] = ...) -> None: ...

class StreamHeader(_message.Message):
    __slots__ = ("wire_dtype", "compression", "chunk_size_bytes", "total_raw_bytes", "num_chunks", "sha256")
    WIRE_DTYPE_FIELD_NUMBER: _ClassVar[int]
    COMPRESSION_FIELD_NUMBER: _ClassVar[int]
    CHUNK_SIZE_BYTES_FIELD_NUMBER: _ClassVar[int]
    TOTAL_RAW_BYTES_FIELD_NUMBER: _ClassVar[int]
    NUM_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    wire_dtype: DType
    compression: Compression
    chunk_size_bytes: int
    total_raw_bytes: int
    num_chunks: int
    sha256: bytes
    def __init__(self, wire_dtype: _Optional[_Union[DType, str]] = ..., compression: _Optional[_Union[Compression, str]] = ..., chunk_size_bytes: _Optional[int] = ..., total_raw_bytes: _Optional[int] = ..., num_chunks: _Optional[int] = ..., sha256: _Optional[bytes] = ...) -> None: ...

class GetExperimentRequest(_message.Message):
    __slots__ = ("site_id", "software_version")
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    SOFTWARE_VERSION_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    software_version: str
    def __init__(self, site_id: _Optional[str] = ..., software_version: _Optional[str] = ...) -> None: ...

class GetExperimentResponse(_message.Message):
    __slots__ = ("experiment", "config_json", "config_sha256", "partition_json")
    EXPERIMENT_FIELD_NUMBER: _ClassVar[int]
    CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    CONFIG_SHA256_FIELD_NUMBER: _ClassVar[int]
    PARTITION_JSON_FIELD_NUMBER: _ClassVar[int]
    experiment: str
    config_json: str
    config_sha256: str
    partition_json: str
    def __init__(self, experiment: _Optional[str] = ..., config_json: _Optional[str] = ..., config_sha256: _Optional[str] = ..., partition_json: _Optional[str] = ...) -> None: ...

class FeatureSpec(_message.Message):
    __slots__ = ("name", "shape")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, name: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class ShardSpec(_message.Message):
    __slots__ = ("episodes_sha256", "num_episodes", "num_frames", "features")
    EPISODES_SHA256_FIELD_NUMBER: _ClassVar[int]
    NUM_EPISODES_FIELD_NUMBER: _ClassVar[int]
    NUM_FRAMES_FIELD_NUMBER: _ClassVar[int]
    FEATURES_FIELD_NUMBER: _ClassVar[int]
    episodes_sha256: str
    num_episodes: int
    num_frames: int
    features: _containers.RepeatedCompositeFieldContainer[FeatureSpec]
    def __init__(self, episodes_sha256: _Optional[str] = ..., num_episodes: _Optional[int] = ..., num_frames: _Optional[int] = ..., features: _Optional[_Iterable[_Union[FeatureSpec, _Mapping]]] = ...) -> None: ...

class RegisterRequest(_message.Message):
    __slots__ = ("site_id", "software_version", "manifest", "initial_sha256", "backend", "supports_proximal", "num_train_samples", "shard", "plugins", "feature_stats", "secagg_public_key")
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    SOFTWARE_VERSION_FIELD_NUMBER: _ClassVar[int]
    MANIFEST_FIELD_NUMBER: _ClassVar[int]
    INITIAL_SHA256_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    SUPPORTS_PROXIMAL_FIELD_NUMBER: _ClassVar[int]
    NUM_TRAIN_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    SHARD_FIELD_NUMBER: _ClassVar[int]
    PLUGINS_FIELD_NUMBER: _ClassVar[int]
    FEATURE_STATS_FIELD_NUMBER: _ClassVar[int]
    SECAGG_PUBLIC_KEY_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    software_version: str
    manifest: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    initial_sha256: bytes
    backend: str
    supports_proximal: bool
    num_train_samples: int
    shard: ShardSpec
    plugins: _containers.RepeatedCompositeFieldContainer[PluginVersion]
    feature_stats: bytes
    secagg_public_key: bytes
    def __init__(self, site_id: _Optional[str] = ..., software_version: _Optional[str] = ..., manifest: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., initial_sha256: _Optional[bytes] = ..., backend: _Optional[str] = ..., supports_proximal: _Optional[bool] = ..., num_train_samples: _Optional[int] = ..., shard: _Optional[_Union[ShardSpec, _Mapping]] = ..., plugins: _Optional[_Iterable[_Union[PluginVersion, _Mapping]]] = ..., feature_stats: _Optional[bytes] = ..., secagg_public_key: _Optional[bytes] = ...) -> None: ...

class PluginVersion(_message.Message):
    __slots__ = ("kind", "name", "distribution", "version")
    KIND_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    DISTRIBUTION_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    kind: str
    name: str
    distribution: str
    version: str
    def __init__(self, kind: _Optional[str] = ..., name: _Optional[str] = ..., distribution: _Optional[str] = ..., version: _Optional[str] = ...) -> None: ...

class RegisterResponse(_message.Message):
    __slots__ = ("experiment", "session_token", "upload_initial", "completed_rounds", "total_rounds", "upload_format", "heartbeat_interval_s")
    EXPERIMENT_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    UPLOAD_INITIAL_FIELD_NUMBER: _ClassVar[int]
    COMPLETED_ROUNDS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_ROUNDS_FIELD_NUMBER: _ClassVar[int]
    UPLOAD_FORMAT_FIELD_NUMBER: _ClassVar[int]
    HEARTBEAT_INTERVAL_S_FIELD_NUMBER: _ClassVar[int]
    experiment: str
    session_token: str
    upload_initial: bool
    completed_rounds: int
    total_rounds: int
    upload_format: StreamHeader
    heartbeat_interval_s: float
    def __init__(self, experiment: _Optional[str] = ..., session_token: _Optional[str] = ..., upload_initial: _Optional[bool] = ..., completed_rounds: _Optional[int] = ..., total_rounds: _Optional[int] = ..., upload_format: _Optional[_Union[StreamHeader, _Mapping]] = ..., heartbeat_interval_s: _Optional[float] = ...) -> None: ...

class WaitRoundRequest(_message.Message):
    __slots__ = ("site_id", "session_token", "after_round", "max_wait_s")
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    AFTER_ROUND_FIELD_NUMBER: _ClassVar[int]
    MAX_WAIT_S_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    session_token: str
    after_round: int
    max_wait_s: float
    def __init__(self, site_id: _Optional[str] = ..., session_token: _Optional[str] = ..., after_round: _Optional[int] = ..., max_wait_s: _Optional[float] = ...) -> None: ...

class ConfigValue(_message.Message):
    __slots__ = ("double_value", "int_value", "string_value")
    DOUBLE_VALUE_FIELD_NUMBER: _ClassVar[int]
    INT_VALUE_FIELD_NUMBER: _ClassVar[int]
    STRING_VALUE_FIELD_NUMBER: _ClassVar[int]
    double_value: float
    int_value: int
    string_value: str
    def __init__(self, double_value: _Optional[float] = ..., int_value: _Optional[int] = ..., string_value: _Optional[str] = ...) -> None: ...

class RoundPlan(_message.Message):
    __slots__ = ("round", "local_steps", "proximal_mu", "deadline_s", "global_sha256", "upload_committed_chunks", "config", "global_id", "normalizer", "secagg")
    class ConfigEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: ConfigValue
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[ConfigValue, _Mapping]] = ...) -> None: ...
    ROUND_FIELD_NUMBER: _ClassVar[int]
    LOCAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    PROXIMAL_MU_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_S_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_SHA256_FIELD_NUMBER: _ClassVar[int]
    UPLOAD_COMMITTED_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_ID_FIELD_NUMBER: _ClassVar[int]
    NORMALIZER_FIELD_NUMBER: _ClassVar[int]
    SECAGG_FIELD_NUMBER: _ClassVar[int]
    round: int
    local_steps: int
    proximal_mu: float
    deadline_s: float
    global_sha256: bytes
    upload_committed_chunks: int
    config: _containers.MessageMap[str, ConfigValue]
    global_id: bytes
    normalizer: bytes
    secagg: SecAggRound
    def __init__(self, round: _Optional[int] = ..., local_steps: _Optional[int] = ..., proximal_mu: _Optional[float] = ..., deadline_s: _Optional[float] = ..., global_sha256: _Optional[bytes] = ..., upload_committed_chunks: _Optional[int] = ..., config: _Optional[_Mapping[str, ConfigValue]] = ..., global_id: _Optional[bytes] = ..., normalizer: _Optional[bytes] = ..., secagg: _Optional[_Union[SecAggRound, _Mapping]] = ...) -> None: ...

class SecAggPeer(_message.Message):
    __slots__ = ("site_id", "public_key", "weight")
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    PUBLIC_KEY_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    public_key: bytes
    weight: float
    def __init__(self, site_id: _Optional[str] = ..., public_key: _Optional[bytes] = ..., weight: _Optional[float] = ...) -> None: ...

class SecAggRound(_message.Message):
    __slots__ = ("peers", "threshold", "scale", "max_abs", "context")
    PEERS_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    SCALE_FIELD_NUMBER: _ClassVar[int]
    MAX_ABS_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_FIELD_NUMBER: _ClassVar[int]
    peers: _containers.RepeatedCompositeFieldContainer[SecAggPeer]
    threshold: int
    scale: float
    max_abs: float
    context: bytes
    def __init__(self, peers: _Optional[_Iterable[_Union[SecAggPeer, _Mapping]]] = ..., threshold: _Optional[int] = ..., scale: _Optional[float] = ..., max_abs: _Optional[float] = ..., context: _Optional[bytes] = ...) -> None: ...

class SecAggDealt(_message.Message):
    __slots__ = ("encrypted_shares", "share_commitments", "seed_commitment", "pair_commitments")
    ENCRYPTED_SHARES_FIELD_NUMBER: _ClassVar[int]
    SHARE_COMMITMENTS_FIELD_NUMBER: _ClassVar[int]
    SEED_COMMITMENT_FIELD_NUMBER: _ClassVar[int]
    PAIR_COMMITMENTS_FIELD_NUMBER: _ClassVar[int]
    encrypted_shares: _containers.RepeatedScalarFieldContainer[bytes]
    share_commitments: _containers.RepeatedScalarFieldContainer[bytes]
    seed_commitment: bytes
    pair_commitments: _containers.RepeatedScalarFieldContainer[bytes]
    def __init__(self, encrypted_shares: _Optional[_Iterable[bytes]] = ..., share_commitments: _Optional[_Iterable[bytes]] = ..., seed_commitment: _Optional[bytes] = ..., pair_commitments: _Optional[_Iterable[bytes]] = ...) -> None: ...

class UnmaskRequest(_message.Message):
    __slots__ = ("round", "inputs", "dealt", "dropped")
    ROUND_FIELD_NUMBER: _ClassVar[int]
    INPUTS_FIELD_NUMBER: _ClassVar[int]
    DEALT_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    round: int
    inputs: _containers.RepeatedScalarFieldContainer[str]
    dealt: _containers.RepeatedScalarFieldContainer[bytes]
    dropped: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, round: _Optional[int] = ..., inputs: _Optional[_Iterable[str]] = ..., dealt: _Optional[_Iterable[bytes]] = ..., dropped: _Optional[_Iterable[str]] = ...) -> None: ...

class WaitRoundResponse(_message.Message):
    __slots__ = ("action", "plan", "completed_rounds", "unmask")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    PLAN_FIELD_NUMBER: _ClassVar[int]
    COMPLETED_ROUNDS_FIELD_NUMBER: _ClassVar[int]
    UNMASK_FIELD_NUMBER: _ClassVar[int]
    action: RoundAction
    plan: RoundPlan
    completed_rounds: int
    unmask: UnmaskRequest
    def __init__(self, action: _Optional[_Union[RoundAction, str]] = ..., plan: _Optional[_Union[RoundPlan, _Mapping]] = ..., completed_rounds: _Optional[int] = ..., unmask: _Optional[_Union[UnmaskRequest, _Mapping]] = ...) -> None: ...

class RevealedShare(_message.Message):
    __slots__ = ("dealer", "x", "y")
    DEALER_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    dealer: str
    x: int
    y: bytes
    def __init__(self, dealer: _Optional[str] = ..., x: _Optional[int] = ..., y: _Optional[bytes] = ...) -> None: ...

class RevealedSeed(_message.Message):
    __slots__ = ("peer", "seed")
    PEER_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    peer: str
    seed: bytes
    def __init__(self, peer: _Optional[str] = ..., seed: _Optional[bytes] = ...) -> None: ...

class UnmaskReply(_message.Message):
    __slots__ = ("site_id", "session_token", "round", "shares", "seeds")
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    SHARES_FIELD_NUMBER: _ClassVar[int]
    SEEDS_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    session_token: str
    round: int
    shares: _containers.RepeatedCompositeFieldContainer[RevealedShare]
    seeds: _containers.RepeatedCompositeFieldContainer[RevealedSeed]
    def __init__(self, site_id: _Optional[str] = ..., session_token: _Optional[str] = ..., round: _Optional[int] = ..., shares: _Optional[_Iterable[_Union[RevealedShare, _Mapping]]] = ..., seeds: _Optional[_Iterable[_Union[RevealedSeed, _Mapping]]] = ...) -> None: ...

class UnmaskAck(_message.Message):
    __slots__ = ("accepted",)
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    accepted: bool
    def __init__(self, accepted: _Optional[bool] = ...) -> None: ...

class DownloadRequest(_message.Message):
    __slots__ = ("site_id", "session_token", "round", "start_seq", "wait_s")
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    START_SEQ_FIELD_NUMBER: _ClassVar[int]
    WAIT_S_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    session_token: str
    round: int
    start_seq: int
    wait_s: float
    def __init__(self, site_id: _Optional[str] = ..., session_token: _Optional[str] = ..., round: _Optional[int] = ..., start_seq: _Optional[int] = ..., wait_s: _Optional[float] = ...) -> None: ...

class DownloadResponse(_message.Message):
    __slots__ = ("header", "chunk", "trailer")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    TRAILER_FIELD_NUMBER: _ClassVar[int]
    header: StreamHeader
    chunk: Chunk
    trailer: StreamTrailer
    def __init__(self, header: _Optional[_Union[StreamHeader, _Mapping]] = ..., chunk: _Optional[_Union[Chunk, _Mapping]] = ..., trailer: _Optional[_Union[StreamTrailer, _Mapping]] = ...) -> None: ...

class UploadOpen(_message.Message):
    __slots__ = ("site_id", "session_token", "round", "kind", "stream", "start_seq", "num_samples", "metrics", "num_episodes", "secagg")
    class MetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    STREAM_FIELD_NUMBER: _ClassVar[int]
    START_SEQ_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    NUM_EPISODES_FIELD_NUMBER: _ClassVar[int]
    SECAGG_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    session_token: str
    round: int
    kind: PayloadKind
    stream: StreamHeader
    start_seq: int
    num_samples: int
    metrics: _containers.ScalarMap[str, float]
    num_episodes: int
    secagg: SecAggDealt
    def __init__(self, site_id: _Optional[str] = ..., session_token: _Optional[str] = ..., round: _Optional[int] = ..., kind: _Optional[_Union[PayloadKind, str]] = ..., stream: _Optional[_Union[StreamHeader, _Mapping]] = ..., start_seq: _Optional[int] = ..., num_samples: _Optional[int] = ..., metrics: _Optional[_Mapping[str, float]] = ..., num_episodes: _Optional[int] = ..., secagg: _Optional[_Union[SecAggDealt, _Mapping]] = ...) -> None: ...

class UploadRequest(_message.Message):
    __slots__ = ("open", "chunk", "trailer")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    TRAILER_FIELD_NUMBER: _ClassVar[int]
    open: UploadOpen
    chunk: Chunk
    trailer: StreamTrailer
    def __init__(self, open: _Optional[_Union[UploadOpen, _Mapping]] = ..., chunk: _Optional[_Union[Chunk, _Mapping]] = ..., trailer: _Optional[_Union[StreamTrailer, _Mapping]] = ...) -> None: ...

class UploadResponse(_message.Message):
    __slots__ = ("committed", "committed_chunks", "duplicate")
    COMMITTED_FIELD_NUMBER: _ClassVar[int]
    COMMITTED_CHUNKS_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    committed: bool
    committed_chunks: int
    duplicate: bool
    def __init__(self, committed: _Optional[bool] = ..., committed_chunks: _Optional[int] = ..., duplicate: _Optional[bool] = ...) -> None: ...

class HeartbeatRequest(_message.Message):
    __slots__ = ("site_id", "session_token", "round", "state")
    SITE_ID_FIELD_NUMBER: _ClassVar[int]
    SESSION_TOKEN_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    site_id: str
    session_token: str
    round: int
    state: str
    def __init__(self, site_id: _Optional[str] = ..., session_token: _Optional[str] = ..., round: _Optional[int] = ..., state: _Optional[str] = ...) -> None: ...

class HeartbeatResponse(_message.Message):
    __slots__ = ("round_open",)
    ROUND_OPEN_FIELD_NUMBER: _ClassVar[int]
    round_open: bool
    def __init__(self, round_open: _Optional[bool] = ...) -> None: ...
