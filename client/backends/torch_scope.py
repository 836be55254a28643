"""The PolicyBackend block methods over torch parameters (any device, any dtype).

A torch backend holds its scope as live parameters plus the snapshot of the round's
global (``_global``, needed for the delta and FedProx): that is the site's whole scope
memory. The daemon writes the received global into the parameters one chunk at a time
and reads the delta the same way, so no float32 copy of the scope or of the delta exists
beside them: at pi0.5's 3.35 B parameters each would be 13.4 GB.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Mapping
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


class TorchScopeBlocks:
    """Mixin: ``_scope_names``, ``_scope`` (parameters) and ``_global`` (their snapshot,
    same shapes) are set by the backend."""

    _scope_names: list[str]
    _scope: list[Any]
    _global: list[Any]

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
        import torch

        with torch.no_grad():
            for param, snap in zip(self._scope, self._global, strict=True):
                snap.copy_(param)  # the global as held here (rounded to the site dtype)

    def read_delta(self, name: str, start: int, stop: int) -> np.ndarray:
        i = self._at(name)
        p = self._scope[i].detach().reshape(-1)[start:stop]
        g = self._global[i].reshape(-1)[start:stop]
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
        g = self._global[i].reshape(-1)[start:stop]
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
