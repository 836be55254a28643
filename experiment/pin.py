"""`decent-vla pin`: write the federated scope into the experiment file.

The server refuses to let the first site to register define the scope (server/scope.py).
For a backend whose scope follows from the experiment alone (numpy) it needs nothing; for
a lerobot policy the scope depends on the pretrained checkpoint, so the pin is computed
the way a site computes its registration: build the backend, take its scope manifest and
the stream digest of its initial float32 scope. Every honest site must then match it.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import structlog
import yaml

from dvla.common import plugins
from dvla.common.atomic import write_bytes_atomic
from dvla.common.codec import stream_digest
from dvla.common.config import ExperimentConfig, NumpyBackendConfig, ScopePinConfig, load_config
from dvla.common.tensors import flatten_f32

log = structlog.get_logger("dvla.run")


def compute_pin(exp: ExperimentConfig, data: str | None = None) -> ScopePinConfig:
    """The scope pin of ``exp``, from a backend built as a site builds it."""
    from dvla.client.backends import SiteData, build_backend

    with tempfile.TemporaryDirectory(prefix="dvla-pin-") as tmp:
        backend = build_backend(
            exp,
            site_id="pin",
            data=SiteData(source=data or exp.data.any_source, episodes=None, val_episodes=None),
            state_dir=Path(tmp),
        )
        manifest = backend.manifest()
        initial = flatten_f32(manifest, backend.get_scope())
    pin = ScopePinConfig(
        manifest_sha256=manifest.digest(),
        num_tensors=len(manifest),
        num_params=manifest.numel,
        initial_sha256=stream_digest(initial, exp.transfer.chunk_size_bytes).hex(),
        chunk_size_bytes=exp.transfer.chunk_size_bytes,
    )
    log.info("scope.pinned", num_tensors=pin.num_tensors, num_params=pin.num_params)
    return pin


_HEADER = (
    "# Written by `decent-vla pin`: the federated scope every site must present",
    "# (manifest digest, sizes, initial weights). Re-run it when the scope changes.",
)


def pin_text(pin: ScopePinConfig) -> str:
    body = yaml.safe_dump({"scope_pin": pin.model_dump(mode="json")}, sort_keys=False)
    return "\n".join(_HEADER) + "\n" + body


def write_pin(path: Path, pin: ScopePinConfig) -> None:
    """Put ``pin`` in the YAML file at ``path``, keeping the rest of its text (comments
    included): an earlier top-level ``scope_pin:`` block is replaced, else it is appended."""
    lines = path.read_text().splitlines(keepends=True)
    out: list[str] = []
    skipping = False
    for line in lines:
        if line.startswith("scope_pin:"):
            skipping = True
            while out and out[-1].rstrip("\n") in _HEADER:
                out.pop()
            continue
        if skipping and (line.startswith((" ", "\t")) or not line.strip()):
            continue
        skipping = False
        out.append(line)
    text = "".join(out)
    if text and not text.endswith("\n"):
        text += "\n"
    write_bytes_atomic(path, (text + pin_text(pin)).encode())


def pin_run(exp: ExperimentConfig, out: Path) -> ExperimentConfig:
    """Remote sites are nobody's own processes: a grpc run pins the scope in its config
    (computed here like a site's registration) before the server starts."""
    if (
        plugins.runtime(exp.fl.execution).sites_local
        or exp.scope_pin is not None
        or isinstance(exp.backend, NumpyBackendConfig)
    ):
        return exp
    stored = load_config(out / "config.yaml").scope_pin  # a resumed run keeps its pin
    if stored is None:
        print("pinning the federated scope (building the policy once) ...", flush=True)
        stored = compute_pin(exp)
    exp = exp.model_copy(update={"scope_pin": stored})
    write_bytes_atomic(
        out / "config.yaml", yaml.safe_dump(exp.model_dump(mode="json"), sort_keys=False).encode()
    )
    return exp
