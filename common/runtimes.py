"""The federated runtime that runs an experiment (``fl.execution``), and whether this
environment has it.

``local`` and ``grpc`` are decent-vla's own server and sites. ``flower`` and ``nvflare``
run the experiment on Flower or NVIDIA FLARE, whose packages are optional extras. The
schema accepts every name on any machine, so a file can be validated, planned and
partitioned where the runtime is not installed; what starts a run calls
``require_runtime`` first, which refuses with the command that installs the extra.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.util import find_spec

from dvla.common.config import ConfigError


@dataclass(frozen=True)
class Runtime:
    name: str  # the fl.execution value
    title: str
    # The top-level package the runtime needs, installed by the decent-vla extra of the
    # runtime's name; None: part of decent-vla itself.
    module: str | None = None


RUNTIMES: dict[str, Runtime] = {
    r.name: r
    for r in (
        Runtime("local", "decent-vla, sites on this machine"),
        Runtime("grpc", "decent-vla, remote sites"),
        Runtime("flower", "Flower", module="flwr"),
        Runtime("nvflare", "NVIDIA FLARE", module="nvflare"),
    )
}


class RuntimeUnavailable(ConfigError):
    """The experiment asks for a runtime whose package this environment lacks.

    A ConfigError, which `decent-vla run` exits with 2 (usage): retrying cannot fix it."""


def install_hint(extra: str) -> str:
    return (
        f"pip install 'decent-vla[{extra}]' (in a checkout: .venv/bin/pip install -e "
        f"'.[{extra}]', or make install, which installs both flower and nvflare)"
    )


def require_runtime(name: str) -> Runtime:
    """The runtime ``fl.execution`` names, once its package is importable here."""
    runtime = RUNTIMES.get(name)
    if runtime is None:
        raise ValueError(f"unknown runtime {name!r}; valid runtimes: {', '.join(RUNTIMES)}")
    # find_spec looks the package up without importing it: flwr and nvflare are heavy.
    if runtime.module is not None and find_spec(runtime.module) is None:
        raise RuntimeUnavailable(
            f"fl.execution is {name!r}, but {runtime.title} is not installed here (the "
            f"{runtime.module!r} package cannot be imported); install it with "
            f"{install_hint(name)}"
        )
    return runtime
