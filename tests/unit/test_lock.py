"""requirements.lock, pyproject.toml and the generated protobuf code agree.

The lock is what `make install` installs (deploy/lock.py): the core dependencies and every
extra in lock.EXTRAS (lerobot, libero, the flower and nvflare peers, dev) in one
resolution. These tests fail when a requirement is edited without `make lock`, when a pin
falls outside a requirement, and when the floors of pyproject.toml fall below what the
generated code refuses at import (grpcio >= GRPC_GENERATED_VERSION, protobuf >= the
gencode version) or grpcio-tools is not the version that generated it.
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "deploy"))
import lock  # noqa: E402

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def _pins() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        if m := PIN.match(line):
            pins[canonicalize_name(m.group(1))] = Version(m.group(2))
    return pins


def _requirements() -> list[Requirement]:
    project = PYPROJECT["project"]
    reqs = [*PYPROJECT["build-system"]["requires"], *project["dependencies"]]
    for extra in lock.EXTRAS:
        reqs += project["optional-dependencies"][extra]
    return [Requirement(r) for r in reqs]


def test_lock_was_resolved_from_this_pyproject() -> None:
    assert lock.recorded_digest() == lock.dependency_digest(), (
        "pyproject.toml's dependencies changed since requirements.lock was resolved: "
        "run `make lock` and commit both"
    )


def test_every_requirement_is_pinned_within_its_range() -> None:
    pins = _pins()
    for req in _requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req} is not in requirements.lock: run `make lock`"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"requirements.lock pins {name}=={pins[name]}, outside pyproject's {req}"
        )


def test_every_pin_carries_hashes() -> None:
    text = (ROOT / "requirements.lock").read_text()
    entries = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 3)[3])
    for entry in entries:
        if PIN.match(entry):
            assert "--hash=sha256:" in entry, f"no hash for {entry.splitlines()[0]}"


def _floor(name: str) -> Version:
    for req in _requirements():
        if canonicalize_name(req.name) == name:
            floors = [Version(s.version) for s in req.specifier if s.operator in (">=", "==")]
            assert floors, f"{req} has no floor"
            return max(floors)
    raise AssertionError(f"{name} is not a requirement")


def test_floors_match_what_the_generated_code_demands() -> None:
    grpc_code = (ROOT / "proto/dvla/v1/federation_pb2_grpc.py").read_text()
    generated = Version(re.search(r"GRPC_GENERATED_VERSION = '([^']+)'", grpc_code).group(1))
    assert _floor("grpcio") >= generated, (
        f"federation_pb2_grpc.py refuses grpcio < {generated}; raise pyproject's floor"
    )
    assert _floor("grpcio-tools") == generated, "make proto must reproduce the committed code"
    # protobuf's ceiling (<7) is flwr's, not the gencode's: a newer runtime loads older
    # gencode, so only the floor is checked here and `make lock` enforces the ceiling.
    pb_code = (ROOT / "proto/dvla/v1/federation_pb2.py").read_text()
    m = re.search(r"Domain\.PUBLIC,\s*(\d+),\s*(\d+),\s*(\d+),", pb_code)
    gencode = Version(".".join(m.groups()))
    assert _floor("protobuf") >= gencode, (
        f"federation_pb2.py refuses protobuf < {gencode}; raise pyproject's floor"
    )
