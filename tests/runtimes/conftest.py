from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.runtimes.equivalence import run
from tests.runtimes.faults import Run


@pytest.fixture(scope="session")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """The execution-local reference of a strategy (and transfer settings: a delta codec),
    run once per test session."""
    done: dict[str, Path] = {}

    def get(strategy: dict[str, Any], transfer: dict[str, Any] | None = None) -> Path:
        key = json.dumps([strategy, transfer or {}], sort_keys=True)
        if key not in done:
            done[key] = run(tmp_path_factory.mktemp("local"), strategy, "local", None, transfer)
        return done[key]

    return get


@pytest.fixture
def runs() -> Iterator[list[Run]]:
    """The fault tests' runs: whatever of them is still running after the test (it
    failed midway) is stopped, Flower's and NVFlare's processes included."""
    started: list[Run] = []
    yield started
    for r in started:
        r.kill_all()
