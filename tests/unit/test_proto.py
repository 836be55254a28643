"""The generated protobuf code is what `make proto` produces from proto/ today."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_generated_code_matches_proto(tmp_path: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            f"-I{ROOT / 'proto'}",
            f"--python_out={tmp_path}",
            f"--pyi_out={tmp_path}",
            f"--grpc_python_out={tmp_path}",
            str(ROOT / "proto/dvla/v1/federation.proto"),
        ],
        check=True,
    )
    for name in ("federation_pb2.py", "federation_pb2.pyi", "federation_pb2_grpc.py"):
        fresh = (tmp_path / "dvla/v1" / name).read_text()
        committed = (ROOT / "proto/dvla/v1" / name).read_text()
        assert fresh == committed, f"proto/dvla/v1/{name} is stale: run `make proto`"


def test_wire_contract_is_frozen() -> None:
    """Guard: v1 changes are additive. Removing or renumbering a field fails here."""
    from dvla.v1 import federation_pb2 as pb

    svc = pb.DESCRIPTOR.services_by_name["Federation"]
    assert [m.name for m in svc.methods] == [
        "GetExperiment",
        "Register",
        "WaitRound",
        "Download",
        "Upload",
        "Heartbeat",
        "Unmask",
    ]
    chunk = {f.name: f.number for f in pb.Chunk.DESCRIPTOR.fields}
    assert chunk == {
        "seq": 1,
        "raw_offset_bytes": 2,
        "raw_length_bytes": 3,
        "frame": 4,
        "raw_xxh3_64": 5,
        "codec": 6,
        "codec_block_size": 7,
        "codec_scales": 8,
    }
    for enum in pb.DESCRIPTOR.enum_types_by_name.values():
        assert enum.values[0].name.endswith("_UNSPECIFIED") and enum.values[0].number == 0
