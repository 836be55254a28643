"""Resolve requirements.lock from pyproject.toml: the one way the lock changes (`make lock`).

The lock pins the whole resolution (every transitive package, with the sha256 of each
of its files) for CPython 3.12 on x86_64 Linux, the platform CI and the sites' Linux
hosts run. `make install` installs exactly it with `pip --require-hashes --no-deps`, so
an install made on any day is the same install. Its first line records a digest of the
dependency tables of pyproject.toml; tests/unit/test_lock.py fails when the two
disagree, so an edited requirement cannot ship without a fresh `make lock`.

Stdlib only: it runs before the project's virtual environment exists.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
# The extras `make install` puts in .venv: sites' policies, LIBERO, the Flower and NVFlare
# peers, and the dev tools. One resolution holds them all, so each must fit the others.
EXTRAS = ("lerobot", "libero", "flower", "nvflare", "dev")
PYTHON_VERSION = "3.12"
PLATFORM = "x86_64-manylinux_2_28"
DIGEST_PREFIX = "# pyproject-dependencies-sha256: "


def dependency_digest(pyproject: Path = ROOT / "pyproject.toml") -> str:
    """sha256 of what the lock is resolved from: dependencies, the locked extras, build."""
    meta = tomllib.loads(pyproject.read_text())
    project = meta["project"]
    tables = {
        "build-system": meta["build-system"]["requires"],
        "dependencies": project["dependencies"],
        "extras": {name: project["optional-dependencies"][name] for name in EXTRAS},
        "requires-python": project["requires-python"],
    }
    return hashlib.sha256(json.dumps(tables, sort_keys=True).encode()).hexdigest()


def recorded_digest(lock: Path = LOCK) -> str | None:
    first = lock.read_text().splitlines()[0] if lock.exists() else ""
    return first[len(DIGEST_PREFIX) :].strip() if first.startswith(DIGEST_PREFIX) else None


def compile_lock(uv: str) -> None:
    cmd = [uv, "pip", "compile", "pyproject.toml"]
    for extra in EXTRAS:
        cmd += ["--extra", extra]
    cmd += [
        "--generate-hashes",
        "--python-version",
        PYTHON_VERSION,
        "--python-platform",
        PLATFORM,
        "--custom-compile-command",
        "make lock",
        "--quiet",
        "-o",
        str(LOCK),
    ]
    subprocess.run(cmd, cwd=ROOT, check=True)
    body = LOCK.read_text()
    LOCK.write_text(f"{DIGEST_PREFIX}{dependency_digest()}\n{body}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uv", default="uv", help="the uv executable that resolves the lock")
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if the lock is stale, resolve nothing"
    )
    args = parser.parse_args()
    if args.check:
        if recorded_digest() != dependency_digest():
            print("requirements.lock is stale against pyproject.toml: run `make lock`")
            return 1
        return 0
    compile_lock(args.uv)
    print(f"wrote {LOCK.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
