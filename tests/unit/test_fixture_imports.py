"""Who may import the tiny-model builders, frozen (issue 16).

A checkpoint loads through ``backends/`` and ``export`` whatever built it; the tiny
builders (``dvla.client.tiny*``) exist for ``decent-vla make-tiny``, the demo and the
tests. The graph is read from the source (lazy imports inside functions included), so
nothing is imported here.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = {"common": "dvla.common", "server": "dvla.server", "client": "dvla.client"}
TINY = "dvla.client.tiny"
# The two product commands that build offline stand-ins on purpose: the demo and
# make-tiny (cli), and the meta-device parameter count's stand-in SmolVLM files (payload).
TINY_IMPORTERS = {"dvla.client.experiment.cli", "dvla.client.payload"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = [PACKAGES[rel.parts[0]], *rel.parts[1:]]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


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
    files = [p for d in PACKAGES for p in (ROOT / d).rglob("*.py")]
    return {_module_name(p): _imports(p) for p in files}


def _is_tiny(module: str) -> bool:
    return module.split(".")[:3] == TINY.split(".") or module.startswith(f"{TINY}_")


def test_only_the_demo_and_payload_commands_import_the_tiny_builders() -> None:
    graph = _graph()
    importers = {m for m, deps in graph.items() if not _is_tiny(m) and any(map(_is_tiny, deps))}
    assert importers == TINY_IMPORTERS


def test_the_tiny_builders_import_each_other_without_a_cycle() -> None:
    graph = _graph()
    tiny = {m: {d for d in deps if _is_tiny(d) and d in graph} for m, deps in graph.items()}
    tiny = {m: deps for m, deps in tiny.items() if _is_tiny(m)}
    assert len(tiny) >= 4, sorted(tiny)
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, f"import cycle: {' -> '.join((*path, module))}"
        if module in done:
            return
        for dep in tiny[module]:
            visit(dep, (*path, module))
        done.add(module)

    for module in tiny:
        visit(module, ())


def test_no_package_module_imports_the_tests() -> None:
    graph = _graph()
    offenders = {m for m, deps in graph.items() if any(d.split(".")[0] == "tests" for d in deps)}
    assert offenders == set()
