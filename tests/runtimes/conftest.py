from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.runtimes.equivalence import run


@pytest.fixture(scope="session")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[[dict[str, Any]], Path]:
    """The execution-local reference of a strategy, run once per test session."""
    done: dict[str, Path] = {}

    def get(strategy: dict[str, Any]) -> Path:
        key = json.dumps(strategy, sort_keys=True)
        if key not in done:
            done[key] = run(tmp_path_factory.mktemp("local"), strategy, "local")
        return done[key]

    return get
