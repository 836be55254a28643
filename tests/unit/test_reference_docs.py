"""Guard: docs/reference/experiment.md and docs/reference/commands.md are generated from
the experiment schema and the commands' parsers (experiment/reference.py); they must not
drift from them."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dvla.common.config import export_json_schema
from dvla.experiment import reference

REGENERATE = reference.REGENERATE


@pytest.mark.parametrize(
    ("path", "render"),
    [
        (reference.EXPERIMENT_MD, reference.experiment_reference),
        (reference.COMMANDS_MD, reference.commands_reference),
    ],
    ids=["experiment.md", "commands.md"],
)
def test_generated_reference_is_current(path: Path, render: Any) -> None:
    rel = path.relative_to(reference.ROOT)
    assert path.is_file(), f"{rel} is missing; run `{REGENERATE}`"
    assert path.read_text() == render(), (
        f"{rel} differs from what the code it documents generates (common/config.py, "
        f"the commands' argparse parsers); run `{REGENERATE}` and commit the result"
    )


def test_check_mode_of_the_regenerate_command_agrees() -> None:
    # The command the failure message names runs and finds nothing to rewrite.
    done = subprocess.run(
        [sys.executable, "-m", "dvla.experiment.reference", "--check"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr


def _paths(schema: dict[str, Any], node: dict[str, Any], prefix: str) -> Iterator[str]:
    defs = schema["$defs"]
    for key, prop in node.get("properties", {}).items():
        path = f"{prefix}.{key}" if prefix else key
        yield path
        refs = [prop] if "$ref" in prop else [*prop.get("anyOf", ()), *prop.get("oneOf", ())]
        for r in refs:
            if "$ref" in r:
                yield from _paths(schema, defs[r["$ref"].rsplit("/", 1)[-1]], path)


def test_every_key_of_the_schema_has_a_row() -> None:
    schema = export_json_schema({"decent-vla"})
    text = reference.EXPERIMENT_MD.read_text()
    missing = [p for p in _paths(schema, schema, "") if f"| `{p}` |" not in text]
    assert missing == [], f"keys without a row: {missing}; run `{REGENERATE}`"
