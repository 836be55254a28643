"""The federated runtime that runs an experiment (``fl.execution``), and whether this
environment has it.

Runtimes are plugins (common/plugins.py, ``dvla.runtimes``). ``local`` and ``grpc`` are
decent-vla's own server and sites. ``flower`` and ``nvflare`` run the experiment on
Flower or NVIDIA FLARE, whose packages are optional extras. The schema accepts every
installed runtime on any machine, so a file can be validated, planned and partitioned
where the runtime's package is not installed; what starts a run calls
``require_runtime`` first, which refuses with the command that installs the extra.
"""

from __future__ import annotations

from importlib.util import find_spec

from dvla.common import plugins
from dvla.common.config import ConfigError
from dvla.common.plugins import RuntimePlugin


class RuntimeUnavailable(ConfigError):
    """The experiment asks for a runtime whose package this environment lacks.

    A ConfigError, which `decent-vla run` exits with 2 (usage): retrying cannot fix it."""


def install_hint(extra: str) -> str:
    return (
        f"pip install 'decent-vla[{extra}]' (in a checkout: .venv/bin/pip install -e "
        f"'.[{extra}]', or make install, which installs both flower and nvflare)"
    )


def require_runtime(name: str) -> RuntimePlugin:
    """The runtime ``fl.execution`` names, once its package is importable here."""
    reg = plugins.registry()
    if name not in reg.names("runtime"):
        raise ValueError(
            f"unknown runtime {name!r}; valid runtimes: {', '.join(reg.names('runtime'))}"
        )
    runtime: RuntimePlugin = reg.get("runtime", name).spec
    # find_spec looks the package up without importing it: flwr and nvflare are heavy.
    if runtime.module is not None and find_spec(runtime.module) is None:
        raise RuntimeUnavailable(
            f"fl.execution is {name!r}, but {runtime.title} is not installed here (the "
            f"{runtime.module!r} package cannot be imported); install it with "
            + (install_hint(runtime.extra) if runtime.extra else f"pip install {runtime.module!r}")
        )
    return runtime
