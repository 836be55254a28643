"""Shared fixtures: pinned BLAS threads and daemon log tails on failure."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture
def procs(request):  # type: ignore[no-untyped-def]
    """Collects started Procs; kills them at the end and prints their logs on failure."""
    started: list = []
    yield started
    failed = getattr(request.node, "rep_call", None)
    for p in started:
        if failed is not None and failed.failed:
            print(p.tail())
        p.kill()


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):  # type: ignore[no-untyped-def]
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)
