"""The PolicyBackend block methods over torch parameters (any device, any dtype).

A torch backend holds its scope as live parameters plus the snapshot of the round's
global (``_global``, needed for the delta and FedProx). The daemon writes the received
global into the parameters one chunk at a time and reads the delta the same way, so no
float32 copy of the scope or of the delta exists beside them: at pi0.5's 3.35 B
parameters each would be 13.4 GB.

The snapshot itself is a file of the state directory (``FileSnapshot``), read back block
by block: held in memory, it was the one thing a site kept beyond what lerobot-train
keeps (1.57 GB at SmolVLA's 0.39 B trained parameters, 13.4 GB at pi0.5's 3.35 B, on the
GPU where the policy lives there). FedProx, which needs the whole global at every step,
loads it into memory for the rounds it runs (``LocalSteps.set_proximal``).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

_local = threading.local()


def _scratch(device: Any, n: int) -> Any:
    """This thread's float32 block of ``n`` elements on ``device`` (grown, never shrunk)."""
    import torch

    held = _local.__dict__.setdefault("scratch", {})
    key = str(device)
    buf = held.get(key)
    if buf is None or buf.numel() < n:
        buf = held[key] = torch.empty(n, dtype=torch.float32, device=device)
    return buf[:n]


class MemorySnapshot:
    """The global as tensors held beside the parameters (any dtype, any device)."""

    def __init__(self, tensors: list[Any]) -> None:
        self._tensors = tensors

    def capture(self, params: list[Any]) -> None:
        import torch

        with torch.no_grad():
            for param, snap in zip(params, self._tensors, strict=True):
                snap.copy_(param)  # the global as held here (rounded to the site dtype)

    def block(self, i: int, start: int, stop: int) -> Any:
        return self._tensors[i].reshape(-1)[start:stop]

    def tensors(self) -> list[Any]:
        return self._tensors


class FileSnapshot:
    """The global as the parameters' raw bytes in one file, tensor after tensor.

    Written when a global is received, read back one block at a time for the delta
    (pread into this thread's buffer: the page cache holds it, not the process).
    """

    BLOCK_BYTES = 16 << 20  # what one write stages (a GPU parameter is copied per block)

    def __init__(self, path: Path, params: list[Any]) -> None:
        self.path = Path(path)
        self._dtypes = [p.dtype for p in params]
        self._devices = [p.device for p in params]
        self._numels = [int(p.numel()) for p in params]
        self._shapes = [tuple(p.shape) for p in params]
        self._itemsizes = [int(p.element_size()) for p in params]
        self._offsets = []
        off = 0
        for n, size in zip(self._numels, self._itemsizes, strict=True):
            self._offsets.append(off)
            off += n * size
        self.nbytes = off
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        os.ftruncate(self._fd, self.nbytes)
        self.capture(params)

    def capture(self, params: list[Any]) -> None:
        import torch

        with torch.no_grad():
            for i, param in enumerate(params):
                flat = param.detach().reshape(-1)
                step = max(1, self.BLOCK_BYTES // self._itemsizes[i])
                for start in range(0, self._numels[i], step):
                    part = flat[start : start + step].to("cpu").contiguous()
                    raw = part.view(torch.uint8).numpy()
                    where = self._offsets[i] + start * self._itemsizes[i]
                    os.pwrite(self._fd, memoryview(raw), where)

    def block(self, i: int, start: int, stop: int) -> Any:
        """Elements ``start:stop`` of tensor ``i``, in its dtype, on its device."""
        import torch

        size = self._itemsizes[i]
        n = (stop - start) * size
        held = _local.__dict__.setdefault("snapshot_buf", {})
        buf = held.get(id(self))
        if buf is None or buf.nbytes < n:
            buf = held[id(self)] = np.empty(max(n, 1), dtype=np.uint8)
        view = buf[:n]
        got = os.preadv(self._fd, [memoryview(view)], self._offsets[i] + start * size)
        if got != n:
            raise OSError(f"{self.path}: short read ({got} of {n} bytes); the file was cut")
        out = torch.from_numpy(view).view(self._dtypes[i])
        return out.to(self._devices[i]) if self._devices[i].type != "cpu" else out

    def tensors(self) -> list[Any]:
        """The whole global, loaded into memory (FedProx's rounds)."""
        import torch

        out = []
        for i, n in enumerate(self._numels):
            t = torch.empty(n, dtype=self._dtypes[i], device=self._devices[i])
            step = max(1, self.BLOCK_BYTES // self._itemsizes[i])
            for start in range(0, n, step):
                stop = min(n, start + step)
                t[start:stop].copy_(self.block(i, start, stop))
            out.append(t.view(self._shapes[i]))
        return out

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class TorchScopeBlocks:
    """Mixin: ``_scope_names``, ``_scope`` (parameters) and ``_global`` (the snapshot of
    their global: a MemorySnapshot or FileSnapshot) are set by the backend."""

    _scope_names: list[str]
    _scope: list[Any]
    _global: MemorySnapshot | FileSnapshot

    def _at(self, name: str) -> int:
        index = self.__dict__.get("_scope_index")
        if index is None:
            index = self.__dict__["_scope_index"] = {n: i for i, n in enumerate(self._scope_names)}
        if name not in index:
            raise KeyError(f"{name!r} is not a scope tensor; the manifest lists {len(index)}")
        return int(index[name])

    def read_scope(self, name: str, start: int, stop: int) -> np.ndarray:
        import torch

        p = self._scope[self._at(name)].detach().reshape(-1)[start:stop]
        return p.to("cpu", torch.float32, copy=True).numpy()

    def write_scope(self, name: str, start: int, values: np.ndarray) -> None:
        import torch

        # view(-1), not reshape: a write must land in the parameter itself (parameters are
        # contiguous; view raises where one would not be).
        p = self._scope[self._at(name)].detach().view(-1)
        with torch.no_grad():
            p[start : start + values.size].copy_(torch.from_numpy(values))

    def write_scope_bf16(self, name: str, start: int, bits: np.ndarray) -> None:
        """``write_scope`` from bfloat16 bits: torch widens them as it copies, on the
        parameters' device (so only bf16 crosses to a GPU), in one pass."""
        import torch

        p = self._scope[self._at(name)].detach().view(-1)
        if not bits.flags.writeable:  # torch.from_numpy warns on read-only arrays
            bits = bits.copy()
        src = torch.from_numpy(bits.view(np.int16)).view(torch.bfloat16)
        with torch.no_grad():
            p[start : start + bits.size].copy_(src)

    def scope_received(self) -> None:
        self._global.capture(self._scope)  # the global as held here (in the site dtype)

    def read_delta(self, name: str, start: int, stop: int) -> np.ndarray:
        i = self._at(name)
        p = self._scope[i].detach().reshape(-1)[start:stop]
        g = self._global.block(i, start, stop)
        out: np.ndarray = (p.float() - g.float()).cpu().numpy()
        return out

    def read_delta_bf16(self, name: str, start: int, stop: int, out: np.ndarray) -> None:
        """``read_delta`` rounded to bfloat16 (nearest even, as common/tensors.py's cast
        for every finite value) into ``out``, a uint16 array of ``stop - start``: torch
        casts on the parameters' device (1.3-2.2 ms per 4 MiB chunk on this CPU, where the
        float32 delta and numpy's cast took 4-6 ms), and only bf16 leaves a GPU."""
        import torch

        i = self._at(name)
        p = self._scope[i].detach().reshape(-1)[start:stop]
        g = self._global.block(i, start, stop)
        # The float32 difference goes to a scratch block of this thread's, reused: fresh
        # temporaries page-faulted in each time cost more than the cast saves.
        scratch = _scratch(p.device, stop - start)
        torch.sub(p.float(), g.float(), out=scratch)  # float() of a float32 block is itself
        torch.from_numpy(out.view(np.int16)).view(torch.bfloat16).copy_(scratch)


class LazyDelta(Mapping[str, np.ndarray]):
    """``TrainResult.delta`` of a torch backend, each tensor computed when read: valid
    until the backend's next ``train`` or global (the daemon reads blocks instead)."""

    def __init__(self, backend: TorchScopeBlocks, shapes: Mapping[str, tuple[int, ...]]) -> None:
        self._backend = backend
        self._shapes = dict(shapes)

    def __getitem__(self, name: str) -> np.ndarray:
        shape = self._shapes[name]
        n = int(np.prod(shape, dtype=np.int64))
        return self._backend.read_delta(name, 0, n).reshape(shape)

    def __iter__(self) -> Iterator[str]:
        return iter(self._shapes)

    def __len__(self) -> int:
        return len(self._shapes)
