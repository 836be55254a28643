"""SCAFFOLD's step correction on a real policy (TrainPlan.step_correction).

With one local step the correction comes after the only optimizer step, so the corrected
delta is the plain one minus lr * correction, element for element; lr_sum is that lr.
"""

from __future__ import annotations

import numpy as np
import pytest

from dvla.client.backend import TrainPlan
from tests.lerobot.helpers import make_backend, make_exp

pytestmark = pytest.mark.lerobot


def test_one_step_moves_by_minus_lr_times_the_correction(
    tiny_policies, synthetic_dataset, tmp_path
):  # type: ignore[no-untyped-def]
    exp = make_exp(tiny_policies("smolvla"), synthetic_dataset, "smolvla", lr=1e-3)
    plain = make_backend(exp, tmp_path / "plain")
    assert plain.supports_step_correction
    g = plain.get_scope()
    res0 = plain.train(TrainPlan(round=0, local_steps=1))
    rng = np.random.default_rng(0)
    correction = {n: rng.normal(size=a.shape).astype(np.float32) for n, a in g.items()}
    b = make_backend(exp, tmp_path / "corrected")
    b.set_scope(g)
    res = b.train(TrainPlan(round=0, local_steps=1, step_correction=correction))
    assert res.lr_sum == res0.lr_sum > 0
    for name in g:
        np.testing.assert_allclose(
            res.delta[name], res0.delta[name] - res.lr_sum * correction[name], atol=1e-6
        )
