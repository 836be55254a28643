"""The allowed imports between the products, frozen (README, "Layout").

    dvla.v1 <- common <- {server, client} <- runtimes <- experiment
    eval -> client, tiny -> client, experiment -> {eval, tiny}

``client`` and ``server`` never import each other; flwr and nvflare are imported only by
their own runtime's folder; torch and lerobot never by ``server`` or ``common``. The graph
is read from the source (imports inside functions included), so nothing is imported here
and a lazy import cannot hide an edge.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# Folder -> the package it is installed as (pyproject's package-dir).
PACKAGES = {
    "proto/dvla/v1": "dvla.v1",
    "common": "dvla.common",
    "server": "dvla.server",
    "client": "dvla.client",
    "eval": "dvla.eval",
    "tiny": "dvla.tiny",
    "runtimes": "dvla.runtimes",
    "experiment": "dvla.experiment",
}
# Package -> the other packages of decent-vla it may import.
ALLOWED: dict[str, set[str]] = {
    "dvla.v1": set(),
    "dvla.common": {"dvla.v1"},
    "dvla.server": {"dvla.common", "dvla.v1"},
    "dvla.client": {"dvla.common", "dvla.v1"},
    "dvla.eval": {"dvla.client", "dvla.common"},
    "dvla.tiny": {"dvla.client", "dvla.common"},
    "dvla.runtimes": {"dvla.server", "dvla.client", "dvla.common", "dvla.v1"},
    "dvla.experiment": {
        "dvla.runtimes",
        "dvla.eval",
        "dvla.tiny",
        "dvla.client",
        "dvla.common",
        "dvla.v1",
    },
}
# Third-party top-level package -> the only module prefixes that may import it.
CONFINED = {
    "flwr": ("dvla.runtimes.flower",),
    "nvflare": ("dvla.runtimes.nvflare",),
}
NO_TORCH = ("dvla.common", "dvla.server")
# The server's rules take a Caller, not a gRPC context (server/api.py): only its gRPC edge
# (the servicer, the health service, main) imports grpc.
SERVER_GRPC_EDGE = {"dvla.server.servicer", "dvla.server.health", "dvla.server.main"}
# The two product commands that build offline stand-ins on purpose: the demo and
# make-tiny (cli), and the meta-device parameter count's stand-in SmolVLM files (payload).
TINY_IMPORTERS = {"dvla.experiment.cli", "dvla.experiment.payload"}


def _files() -> Iterator[tuple[str, Path]]:
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path.name.endswith(("_pb2.py", "_pb2_grpc.py")):
                continue
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [package, *rel.parts]
            if parts[-1] == "__init__":
                parts.pop()
            yield ".".join(parts), path


def _imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    return found


def _graph() -> dict[str, set[str]]:
    return {module: _imports(path) for module, path in _files()}


def _package(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_every_folder_is_a_package_of_the_layout() -> None:
    graph = _graph()
    assert {_package(m) for m in graph} == set(ALLOWED)
    assert set(PACKAGES.values()) == set(ALLOWED)


def test_every_import_between_products_is_allowed() -> None:
    offenders = sorted(
        f"{m} -> {dep}"
        for m, deps in _graph().items()
        for dep in deps
        if dep.startswith("dvla.")
        and _package(dep) != _package(m)
        and _package(dep) not in ALLOWED[_package(m)]
    )
    assert offenders == []


@pytest.mark.parametrize("third_party", sorted(CONFINED))
def test_framework_imports_stay_in_their_runtime(third_party: str) -> None:
    offenders = sorted(
        m
        for m, deps in _graph().items()
        if any(d.split(".")[0] == third_party for d in deps)
        and not m.startswith(CONFINED[third_party])
    )
    assert offenders == []


def test_the_server_and_common_never_import_torch_or_lerobot() -> None:
    offenders = sorted(
        m
        for m, deps in _graph().items()
        if m.startswith(NO_TORCH) and any(d.split(".")[0] in ("torch", "lerobot") for d in deps)
    )
    assert offenders == []


def test_only_the_server_s_grpc_edge_imports_grpc() -> None:
    offenders = sorted(
        m
        for m, deps in _graph().items()
        if _package(m) == "dvla.server"
        and m not in SERVER_GRPC_EDGE
        and any(d.split(".")[0] == "grpc" for d in deps)
    )
    assert offenders == []


def test_no_module_level_import_cycle() -> None:
    """Module-level imports only: a function may import lazily what imports it."""
    top: dict[str, set[str]] = {}
    for module, path in _files():
        deps: set[str] = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                deps.add(node.module)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        top[module] = deps
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, f"import cycle: {' -> '.join((*path, module))}"
        if module in done:
            return
        for dep in sorted(top[module]):
            if dep in top and dep != module:
                visit(dep, (*path, module))
        done.add(module)

    for module in sorted(top):
        visit(module, ())


def test_no_import_cycle_between_the_modules_of_experiment() -> None:
    """report and paper_tables imported each other (issue 24): lazily or not, the
    orchestrator's modules form no circle."""
    graph = {m: d for m, d in _graph().items() if m.startswith("dvla.experiment")}
    for module, deps in graph.items():
        for dep in deps & set(graph):
            assert module not in graph[dep], f"{module} <-> {dep}"


def test_only_the_demo_and_payload_commands_import_the_tiny_builders() -> None:
    graph = _graph()
    importers = {
        m
        for m, deps in graph.items()
        if _package(m) != "dvla.tiny" and any(_package(d) == "dvla.tiny" for d in deps)
    }
    assert importers == TINY_IMPORTERS


def test_no_package_module_imports_the_tests() -> None:
    offenders = {m for m, deps in _graph().items() if any(d.split(".")[0] == "tests" for d in deps)}
    assert offenders == set()
