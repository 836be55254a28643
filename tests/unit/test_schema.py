"""Guard: configs/schema.json is the experiment schema users and editors validate against;
it must not drift from common/config.py and decent-vla's own plugins (the schema of an
environment with more plugins installed is ``python -m dvla.common.config --installed``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from dvla.common.config import export_json_schema

SCHEMA = Path(__file__).resolve().parents[2] / "configs" / "schema.json"
REGENERATE = "python -m dvla.common.config > configs/schema.json"


def expected_schema_text() -> str:
    return json.dumps(export_json_schema({"decent-vla"}), indent=2, sort_keys=True) + "\n"


def test_schema_json_matches_the_models() -> None:
    assert SCHEMA.is_file(), f"{SCHEMA} is missing; run `{REGENERATE}`"
    assert SCHEMA.read_text() == expected_schema_text(), (
        f"{SCHEMA} differs from the pydantic models in common/config.py; run "
        f"`{REGENERATE}` and commit the result"
    )


def test_regenerate_command_prints_the_schema() -> None:
    # The command the failure message tells a contributor to run must produce the file.
    out = subprocess.run(
        [sys.executable, "-m", "dvla.common.config"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    assert out.stdout == expected_schema_text()
    assert out.stderr == ""


def test_schema_is_strict_and_names_the_unions() -> None:
    schema = export_json_schema()
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == {"name", "backend"}
    assert schema["properties"]["backend"]["discriminator"]["propertyName"] == "name"
