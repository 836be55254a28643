"""FedProx on a real policy: the proximal term changes the update by exactly its gradient.

After ``set_scope`` theta equals theta_global, so the first step's proximal gradient is
zero and both runs share the same theta_1. Step 2 draws the same batch and noise (seeded by
site and round), so its loss gradient g_2 is the same too; the runs differ only by
mu * (theta_1 - theta_global) in the gradient. AdamW's first moment after two steps is
beta1 * (1 - beta1) * g_1 + (1 - beta1) * g_2, hence
m(mu) - m(0) = (1 - beta1) * mu * (theta_1 - theta_global), with theta_1 - theta_global
measured independently as the one-step delta.
"""

from __future__ import annotations

import numpy as np
import pytest

from dvla.client.backend import TrainPlan
from tests.lerobot.helpers import make_backend, make_exp

pytestmark = pytest.mark.lerobot

MU = 0.5


def _first_moments(backend) -> dict[str, np.ndarray]:
    state = backend.optimizer.state
    return {
        n: state[p]["exp_avg"].numpy().copy() for n, p in backend.layout.scope.items() if p in state
    }


@pytest.mark.parametrize("policy", ["smolvla", "pi05"])
def test_proximal_term_adds_its_gradient(tiny_policies, synthetic_dataset, tmp_path, policy):
    exp = make_exp(tiny_policies(policy), synthetic_dataset, policy, lr=1e-3)
    one = make_backend(exp, tmp_path / "one")
    one.grad_clip_norm = float("inf")
    g = one.get_scope()
    delta_1 = one.train(TrainPlan(round=0, local_steps=1)).delta
    runs = {}
    for mu in (0.0, MU):
        b = make_backend(exp, tmp_path / f"mu{mu}")
        # Clipping (pi0.5's preset clips at 1.0) rescales loss and proximal gradient
        # together, as if the term were in the loss; lifted here to compare them additively.
        b.grad_clip_norm = float("inf")
        b.set_scope(g)
        res = b.train(TrainPlan(round=0, local_steps=2, config={"proximal_mu": mu}))
        runs[mu] = (_first_moments(b), res.delta)
    beta1 = b.optimizer.param_groups[0]["betas"][0]
    m0, mmu = runs[0.0][0], runs[MU][0]
    assert m0.keys() == mmu.keys() and m0
    worst = 0.0
    for name in m0:
        expected = (1 - beta1) * MU * delta_1[name]
        got = mmu[name] - m0[name]
        np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-7, err_msg=name)
        worst = max(worst, float(np.abs(expected).max()))
    assert worst > 0  # the check saw a non-zero proximal gradient
    assert any(not np.array_equal(runs[0.0][1][k], runs[MU][1][k]) for k in runs[0.0][1])


def test_zero_mu_is_plain_training(tiny_policies, synthetic_dataset, tmp_path):
    exp = make_exp(tiny_policies("smolvla"), synthetic_dataset, "smolvla")
    a = make_backend(exp, tmp_path / "a").train(TrainPlan(round=0, local_steps=2)).delta
    b = (
        make_backend(exp, tmp_path / "b")
        .train(TrainPlan(round=0, local_steps=2, config={"proximal_mu": 0.0}))
        .delta
    )
    assert all(np.array_equal(a[k], b[k]) for k in a)  # and runs are deterministic
