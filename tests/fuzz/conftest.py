"""Hypothesis profiles for the fuzz harness (issue 13, item 5).

`make test` runs the ``default`` profile: a few hundred cases per target, and it replays
the committed corpus (``tests/fuzz/corpus``: every case that ever failed, as Hypothesis
saved it) without writing to it. `make fuzz` runs the ``fuzz`` profile: many more cases,
and whatever fails is saved into the corpus, to be committed with its fix.
"""

from __future__ import annotations

import os
from pathlib import Path

from hypothesis import HealthCheck, settings
from hypothesis.database import DirectoryBasedExampleDatabase, ReadOnlyDatabase

CORPUS = DirectoryBasedExampleDatabase(Path(__file__).parent / "corpus")
_COMMON = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=False)

settings.register_profile("default", max_examples=150, database=ReadOnlyDatabase(CORPUS), **_COMMON)
settings.register_profile("fuzz", max_examples=5000, database=CORPUS, **_COMMON)
settings.load_profile(os.environ.get("DVLA_FUZZ_PROFILE", "default"))
