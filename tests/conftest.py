"""Shared fixtures: pinned BLAS threads and daemon log tails on failure."""

from __future__ import annotations

import os
from pathlib import Path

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


@pytest.fixture(scope="session")
def so101_two_sites(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two synthetic SO-101 sites that own their data (the paper's two-site split, small)
    with wrist_roll 100 degrees apart, and a tiny pi0.5 built on site-a's features: built
    once for the lerobot and the loopback tests of site-owned statistics."""
    pytest.importorskip("lerobot")
    from dvla.client.so101 import make_synthetic_so101
    from dvla.tiny import build_tiny_policy

    root = tmp_path_factory.mktemp("so101-two-sites")
    paths = make_synthetic_so101(
        root / "data",
        split="tasks",
        episodes_per_task=2,
        frames_per_episode=12,
        image_size=(24, 32),
        calibration=SO101_CALIBRATION,
        pooled=False,
    )
    paths["policy"] = build_tiny_policy("pi05", root / "tiny-pi05", paths["site-a"])
    return paths


# site-b's wrist_roll reads 100 degrees above site-a's, as the paper's sites A and B.
SO101_CALIBRATION = {"site-a": {"wrist_roll": (-50.0, 1.0)}, "site-b": {"wrist_roll": (50.0, 1.0)}}
