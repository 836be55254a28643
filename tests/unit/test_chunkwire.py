"""Chunk messages by hand: the same bytes as protobuf, and nothing protobuf would refuse."""

from __future__ import annotations

import pytest

from dvla.common.chunkwire import (
    ChunkMessage,
    decode_download_response,
    decode_upload_request,
    encode_chunk,
)
from dvla.v1 import federation_pb2 as pb

CASES = [
    (0, 0, 0, b"", 0),
    (1, 4096, 4096, b"\x00" * 10, 1),
    (2**40, 2**50 + 3, 2**32 - 1, bytes(range(256)) * 3, 2**64 - 1),
    (7, 0, 300, b"x", 0),
]


@pytest.mark.parametrize("case", CASES)
def test_encoding_is_byte_identical_to_protobuf(case) -> None:  # type: ignore[no-untyped-def]
    seq, off, length, frame, xxh = case
    want = pb.UploadRequest(
        chunk=pb.Chunk(
            seq=seq, raw_offset_bytes=off, raw_length_bytes=length, frame=frame, raw_xxh3_64=xxh
        )
    ).SerializeToString()
    assert encode_chunk(seq, off, length, frame, xxh) == want
    assert ChunkMessage(seq, off, length, memoryview(frame), xxh).SerializeToString() == want
    # Download responses carry the chunk in the same field.
    down = pb.DownloadResponse(chunk=pb.Chunk(seq=seq, frame=frame)).SerializeToString()
    assert encode_chunk(seq, 0, 0, frame, 0) == down


@pytest.mark.parametrize("case", CASES)
def test_decoding_matches_protobuf_and_does_not_copy_the_frame(case) -> None:  # type: ignore[no-untyped-def]
    data = encode_chunk(*case)
    msg = decode_upload_request(data)
    assert isinstance(msg, ChunkMessage) and msg.WhichOneof("item") == "chunk"
    ref = pb.UploadRequest.FromString(data).chunk
    got = msg.chunk
    assert (got.seq, got.raw_offset_bytes, got.raw_length_bytes, got.raw_xxh3_64) == (
        ref.seq,
        ref.raw_offset_bytes,
        ref.raw_length_bytes,
        ref.raw_xxh3_64,
    )
    assert bytes(got.frame) == ref.frame
    if case[3]:
        assert isinstance(got.frame, memoryview) and got.frame.obj is data


def test_fields_in_another_order_and_unknown_fields_decode_as_protobuf_does() -> None:
    body = (
        b"\x29"
        + (9).to_bytes(8, "little")  # xxh3 first
        + b"\x22\x03abc"
        + b"\xf8\x01\x07"  # unknown varint field 31
        + b"\x18\x03\x10\x0a\x08\x05"
    )
    data = b"\x12" + bytes([len(body)]) + body
    ref = pb.UploadRequest.FromString(data)
    c = ref.chunk
    assert (c.seq, c.raw_offset_bytes, c.raw_length_bytes, c.frame, c.raw_xxh3_64) == (
        5,
        10,
        3,
        b"abc",
        9,
    )
    msg = decode_upload_request(data)
    assert isinstance(msg, ChunkMessage)
    got = (msg.seq, msg.raw_offset_bytes, msg.raw_length_bytes, bytes(msg.frame), msg.raw_xxh3_64)
    assert got == (5, 10, 3, b"abc", 9)


def test_other_messages_and_odd_chunks_go_through_protobuf() -> None:
    opening = pb.UploadRequest(open=pb.UploadOpen(site_id="s", round=3)).SerializeToString()
    msg = decode_upload_request(opening)
    assert isinstance(msg, pb.UploadRequest) and msg.open.site_id == "s"
    trailer = pb.DownloadResponse(trailer=pb.StreamTrailer(num_chunks=2)).SerializeToString()
    assert decode_download_response(trailer).trailer.num_chunks == 2
    # A chunk whose frame field has the wrong wire type is protobuf's to judge.
    odd = b"\x12\x02\x20\x01"
    assert isinstance(decode_upload_request(odd), pb.UploadRequest)
    # Truncated bytes: protobuf raises, and so does the fast path's fallback.
    with pytest.raises(Exception, match=r"(?i)error|truncated|parse"):
        decode_upload_request(encode_chunk(1, 2, 3, b"abcdef", 4)[:-3])
