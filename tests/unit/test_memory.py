"""common/memory.py in a process of its own: with the server's malloc settings, freed
chunk buffers stay in the heap, and release_free_heap() gives them back."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCRIPT = """
import json, sys
from dvla.common.memory import release_free_heap, tune_malloc

def anon_kib():
    for line in open("/proc/self/status"):
        if line.startswith("RssAnon:"):
            return int(line.split()[1])

if not tune_malloc():
    print(json.dumps({"glibc": False})); sys.exit(0)
base = anon_kib()
# 64 chunk buffers of 4 MiB (under the 32 MiB mmap threshold: from the heap), of which
# every other one is freed, as streams that end at different times leave them: the holes
# are inside the heap, where glibc's own trim (the heap's top only) cannot reach them.
bufs = [bytearray(4 << 20) for _ in range(64)]
held = anon_kib()
del bufs[::2]
kept = anon_kib()
release_free_heap()
print(json.dumps({"glibc": True, "base": base, "held": held, "kept": kept, "after": anon_kib()}))
"""


def test_freed_chunk_buffers_go_back_to_the_os_when_asked() -> None:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120, check=True
    )
    got = json.loads(out.stdout)
    if not got["glibc"]:
        pytest.skip("not glibc: tune_malloc and release_free_heap do nothing")
    grown = got["held"] - got["base"]
    assert grown > 200 * 1024  # the 256 MiB of buffers were resident
    assert got["held"] - got["kept"] < 16 * 1024  # freed, but the heap kept the holes
    assert got["kept"] - got["after"] > 100 * 1024  # the trim gave (most of) 128 MiB back
