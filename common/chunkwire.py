"""Chunk messages without protobuf's copies: the bulk path of Upload and Download.

On the wire a chunk is an ordinary protobuf message (``UploadRequest`` or
``DownloadResponse`` with its field 2, a ``Chunk``), and any protobuf peer reads and writes
it. This module encodes and decodes those messages by hand, because protobuf's Python
runtime copies a multi-MB frame three times on the way out (into the Chunk, into the outer
message, into the serialized bytes) and twice on the way in (out of gRPC's bytes, out of
the message as ``bytes``): here encoding joins a few header bytes and the frame once, and
decoding hands the frame out as a memoryview of the bytes gRPC received. The issue's own
figures put one protobuf message per chunk at half the raw gRPC byte throughput.

Every other message (open, header, trailer) goes through protobuf; so does a chunk
message with anything unexpected in it, so the decoder never accepts what protobuf
would not.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import grpc

from dvla.v1 import federation_pb2 as pb

SERVICE = "dvla.v1.Federation"
_OUTER_TAG = 0x12  # field 2 (chunk), length-delimited: the same in both stream messages
_U64 = (1 << 64) - 1
_fixed64 = struct.Struct("<Q")


class ChunkMessage:
    """A decoded (or to be encoded) chunk message; quacks like the protobuf one."""

    __slots__ = (
        "codec",
        "codec_block_size",
        "codec_scales",
        "frame",
        "raw_length_bytes",
        "raw_offset_bytes",
        "raw_xxh3_64",
        "seq",
    )

    def __init__(
        self,
        seq: int,
        raw_offset_bytes: int,
        raw_length_bytes: int,
        frame: bytes | memoryview,
        raw_xxh3_64: int,
        codec: str = "",
        codec_block_size: int = 0,
        codec_scales: int = 0,
    ) -> None:
        self.seq = seq
        self.raw_offset_bytes = raw_offset_bytes
        self.raw_length_bytes = raw_length_bytes
        self.frame = frame
        self.raw_xxh3_64 = raw_xxh3_64
        self.codec = codec
        self.codec_block_size = codec_block_size
        self.codec_scales = codec_scales

    def WhichOneof(self, name: str) -> str:
        return "chunk"

    @property
    def chunk(self) -> ChunkMessage:
        return self

    def SerializeToString(self) -> bytes:
        return encode_chunk(
            self.seq,
            self.raw_offset_bytes,
            self.raw_length_bytes,
            self.frame,
            self.raw_xxh3_64,
            (self.codec, self.codec_block_size, self.codec_scales),
        )


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


# A lossy codec chunk's declaration: (codec name, block size, scale count).
CodecDecl = tuple[str, int, int]
_NO_CODEC: CodecDecl = ("", 0, 0)
MAX_CODEC_NAME_BYTES = 64


def chunk_message_parts(
    seq: int,
    raw_offset: int,
    raw_length: int,
    frame_length: int,
    raw_xxh3_64: int,
    codec: CodecDecl = _NO_CODEC,
) -> tuple[bytes, bytes]:
    """The bytes protobuf would write for the message ``{chunk: {...}}`` around its frame
    (proto3: fields in number order, zero scalars left out): (before it, after it)."""
    head = bytearray()
    if seq:
        head += b"\x08" + _varint(seq)
    if raw_offset:
        head += b"\x10" + _varint(raw_offset)
    if raw_length:
        head += b"\x18" + _varint(raw_length)
    if frame_length:
        head += b"\x22" + _varint(frame_length)
    tail = b"\x29" + _fixed64.pack(raw_xxh3_64) if raw_xxh3_64 else b""
    name, block, scales = codec
    if name:
        raw_name = name.encode()
        tail += b"\x32" + _varint(len(raw_name)) + raw_name
    if block:
        tail += b"\x38" + _varint(block)
    if scales:
        tail += b"\x40" + _varint(scales)
    body = len(head) + frame_length + len(tail)
    return bytes((_OUTER_TAG,)) + _varint(body) + bytes(head), tail


def encode_chunk(
    seq: int,
    raw_offset: int,
    raw_length: int,
    frame: bytes | memoryview,
    raw_xxh3_64: int,
    codec: CodecDecl = _NO_CODEC,
) -> bytes:
    """The chunk's message, with one copy of the frame."""
    head, tail = chunk_message_parts(seq, raw_offset, raw_length, len(frame), raw_xxh3_64, codec)
    return b"".join((head, frame, tail))


class SerializedChunk:
    """A chunk message kept as its serialized bytes (the broadcast's, written once per
    round and sent to every site as they are); ``frame`` is a view of them."""

    __slots__ = ("codec", "frame", "message", "raw_length", "raw_offset", "raw_xxh3_64", "seq")

    def __init__(
        self,
        seq: int,
        raw_offset: int,
        raw_length: int,
        raw_xxh3_64: int,
        message: bytes,
        frame_at: int,
        frame_length: int,
        codec: CodecDecl = _NO_CODEC,
    ) -> None:
        self.seq, self.raw_offset, self.raw_length = seq, raw_offset, raw_length
        self.raw_xxh3_64 = raw_xxh3_64
        self.codec = codec
        self.message = message
        self.frame = memoryview(message)[frame_at : frame_at + frame_length]

    def SerializeToString(self) -> bytes:
        return self.message


def _read_varint(mv: memoryview, pos: int) -> tuple[int, int]:
    n = shift = 0
    while True:
        b = mv[pos]
        pos += 1
        n |= (b & 0x7F) << shift
        if b < 0x80:
            return n & _U64, pos
        shift += 7
        if shift >= 70:
            raise ValueError("varint too long")


def _parse(data: bytes) -> ChunkMessage | None:
    mv = memoryview(data)
    if not len(mv) or mv[0] != _OUTER_TAG:
        return None
    length, pos = _read_varint(mv, 1)
    if pos + length != len(mv):
        return None  # more than one field at the top: let protobuf sort it out
    fields = {1: 0, 2: 0, 3: 0, 5: 0, 7: 0, 8: 0}
    frame: memoryview = mv[0:0]
    codec = ""
    while pos < len(mv):
        key, pos = _read_varint(mv, pos)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _read_varint(mv, pos)
            if field in (1, 2, 3, 7, 8):
                fields[field] = value
        elif wire == 1:
            if pos + 8 > len(mv):
                return None
            if field == 5:
                (fields[5],) = _fixed64.unpack_from(mv, pos)
            pos += 8
        elif wire == 2:
            n, pos = _read_varint(mv, pos)
            if pos + n > len(mv):
                return None
            if field == 4:
                frame = mv[pos : pos + n]
            elif field == 6:
                if n > MAX_CODEC_NAME_BYTES:
                    return None  # protobuf reads it; the server refuses the name
                codec = bytes(mv[pos : pos + n]).decode()  # not UTF-8: protobuf's error
            pos += n
        elif wire == 5:
            pos += 4
        else:
            return None
        if (field in (1, 2, 3, 7, 8) and wire != 0) or (field in (4, 6) and wire != 2):
            return None
        if field == 5 and wire != 1:
            return None
    if pos != len(mv):
        return None
    return ChunkMessage(
        fields[1],
        fields[2],
        fields[3] & 0xFFFFFFFF,
        frame,
        fields[5],
        codec,
        fields[7] & 0xFFFFFFFF,
        fields[8] & 0xFFFFFFFF,
    )


def chunk_decoder(fallback: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    """A deserializer: chunk messages by hand, anything else by ``fallback``."""

    def decode(data: bytes) -> Any:
        try:
            msg = _parse(data)
        except (IndexError, ValueError):
            msg = None
        return msg if msg is not None else fallback(data)

    return decode


def _serialize(msg: Any) -> bytes:
    out: bytes = msg.SerializeToString()
    return out


decode_upload_request = chunk_decoder(pb.UploadRequest.FromString)
decode_download_response = chunk_decoder(pb.DownloadResponse.FromString)


def federation_stub(channel: grpc.Channel) -> Any:
    """The generated Federation stub, with Upload and Download on the chunk fast path."""
    from dvla.v1 import federation_pb2_grpc as pb_grpc

    stub = pb_grpc.FederationStub(channel)
    stub.Upload = channel.stream_unary(
        f"/{SERVICE}/Upload",
        request_serializer=_serialize,
        response_deserializer=pb.UploadResponse.FromString,
    )
    stub.Download = channel.unary_stream(
        f"/{SERVICE}/Download",
        request_serializer=pb.DownloadRequest.SerializeToString,
        response_deserializer=decode_download_response,
    )
    return stub


def add_federation_servicer(servicer: Any, server: grpc.Server) -> None:
    """Register the servicer like the generated code, with the chunk fast path."""
    h = grpc
    unary = [
        ("GetExperiment", pb.GetExperimentRequest, pb.GetExperimentResponse),
        ("Register", pb.RegisterRequest, pb.RegisterResponse),
        ("WaitRound", pb.WaitRoundRequest, pb.WaitRoundResponse),
        ("Heartbeat", pb.HeartbeatRequest, pb.HeartbeatResponse),
        ("Unmask", pb.UnmaskReply, pb.UnmaskAck),
    ]
    handlers: dict[str, grpc.RpcMethodHandler] = {
        name: h.unary_unary_rpc_method_handler(
            getattr(servicer, name),
            request_deserializer=req.FromString,
            response_serializer=resp.SerializeToString,
        )
        for name, req, resp in unary
    }
    handlers["Download"] = h.unary_stream_rpc_method_handler(
        servicer.Download,
        request_deserializer=pb.DownloadRequest.FromString,
        response_serializer=_serialize,
    )
    handlers["Upload"] = h.stream_unary_rpc_method_handler(
        servicer.Upload,
        request_deserializer=decode_upload_request,
        response_serializer=pb.UploadResponse.SerializeToString,
    )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE, handlers),))
    server.add_registered_method_handlers(SERVICE, handlers)
