"""The normalizer a round's plan carries (common/normalizer.py): canonical bytes, and
refusals that say what is wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dvla.common import normalizer

STATS = {
    "action": {
        "mean": np.array([1.5, -2.0], np.float32),
        "std": np.array([0.5, 3.0], np.float32),
        "count": np.array([40], np.float32),
    },
    "observation.images.overhead": {"mean": np.full((3, 1, 1), 0.4, np.float32)},
}


def test_round_trip_is_exact_and_canonical() -> None:
    data = normalizer.encode(STATS)
    back = normalizer.decode(data)
    assert back.keys() == STATS.keys()
    for feature, per in STATS.items():
        for name, value in per.items():
            assert back[feature][name].shape == value.shape
            np.testing.assert_array_equal(back[feature][name], value)
    # Same statistics in another order: the same bytes, so one digest per normalizer.
    shuffled = {k: dict(reversed(list(v.items()))) for k, v in reversed(list(STATS.items()))}
    assert normalizer.encode(shuffled) == data
    assert normalizer.digest(data) == normalizer.digest(normalizer.encode(back))


def _doc(**change: object) -> bytes:
    doc = json.loads(normalizer.encode(STATS))
    doc["action"].update(change)
    return json.dumps(doc).encode()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"not json", "is not JSON"),
        (b"x" * 100, "over the 64 bound"),
        (_doc(median={"shape": [2], "values": [0, 0]}), "unknown statistics ['median']"),
        (_doc(mean={"shape": [3], "values": [0, 0]}), "has 2 values for shape [3]"),
        (_doc(mean={"shape": [2], "values": [0, float("nan")]}), "not a finite number"),
        (_doc(std={"shape": [2], "values": [1, -1]}), "action.std is negative"),
        (_doc(mean={"shape": [-2], "values": []}), "invalid shape [-2]"),
        (json.dumps({"action": {}}).encode(), "holds no statistics"),
    ],
)
def test_refusals_name_the_problem(data: bytes, message: str) -> None:
    with pytest.raises(normalizer.NormalizerError) as e:
        normalizer.decode(
            data, max_bytes=64 if len(data) == 100 else normalizer.MAX_NORMALIZER_BYTES
        )
    assert message in str(e.value)
