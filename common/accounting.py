"""The privacy accountant of a DP run: the (epsilon, delta) its rounds have cost so far.

Central DP (``privacy.mode: central``, DP-FedAvg, McMahan et al. 2018) is user-level: a
site is the unit, and two federations are adjacent when one has a site the other lacks
(add-or-remove-one). A round is the Gaussian mechanism on the sum of clipped updates
(sensitivity C, noise sigma x C), subsampled at the round's rate q = drawn / pool size
(``server/sampling.py``'s Draw). The sampler draws a fixed-size set of the pool, not a
Poisson sample; accounting it as Poisson at the same rate is the DP-FedAvg / TensorFlow
Federated convention, and it is exact only at q = 1 (``fl.fraction_fit: 1.0``, every
site every round: no amplification by sampling is claimed).

Local DP (``privacy.mode: local``): each site runs an accountant of its own. What a site
uploads is its clipped update plus N(0, (sigma C)^2); under replace-one adjacency (the
site's dataset swapped for another) two clipped updates differ by up to 2C, so a round
is a Gaussian of noise multiplier sigma / 2, with no amplification (the site knows it
was drawn).

Both go through Google's dp-accounting: its Renyi-DP accountant at the integer orders
2..64 and 128, 256, 512 (fractional orders make absl print convergence warnings), or its
privacy-loss-distribution accountant. A noise multiplier of 0 is no privacy at all: the
epsilon is infinite, and is reported as such rather than handed to dp-accounting.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Literal

from dvla.common.config import PrivacyConfig

if TYPE_CHECKING:
    import dp_accounting

Kind = Literal["rdp", "pld"]
RDP_ORDERS: tuple[int, ...] = (*range(2, 65), 128, 256, 512)


def _event(sigma: float, rate: float) -> dp_accounting.DpEvent:
    import dp_accounting  # 1.5 s of imports (scipy): only where an epsilon is asked

    gaussian = dp_accounting.GaussianDpEvent(sigma)
    return gaussian if rate >= 1.0 else dp_accounting.PoissonSampledDpEvent(rate, gaussian)


class Accountant:
    """The rounds charged so far (their sampling rates), and the epsilon they cost at
    ``delta``. The rates are the whole state: a checkpoint keeps them and
    ``from_rates`` rebuilds the same accountant."""

    def __init__(self, noise_multiplier: float, delta: float, kind: Kind = "rdp") -> None:
        if noise_multiplier < 0 or not 0 < delta < 1:
            raise ValueError(
                f"an accountant needs noise_multiplier >= 0 and 0 < delta < 1, got "
                f"noise_multiplier {noise_multiplier} and delta {delta}"
            )
        if kind not in ("rdp", "pld"):
            raise ValueError(f"privacy.accountant {kind!r} is unknown: valid are rdp, pld")
        self.noise_multiplier = float(noise_multiplier)
        self.delta = float(delta)
        self.kind: Kind = kind
        self._rates: list[float] = []
        self._epsilon: float | None = None  # of self._rates, computed once
        # epsilon_if's answers since the last compose: the budget check asks before the
        # round and the round's charge then costs nothing more (PLD: seconds per ask
        # after hundreds of rounds).
        self._ahead: dict[float, float] = {}

    @classmethod
    def from_rates(
        cls, noise_multiplier: float, delta: float, kind: Kind, rates: Iterable[float]
    ) -> Accountant:
        a = cls(noise_multiplier, delta, kind)
        for r in rates:
            a.compose(r)
        return a

    @property
    def rates(self) -> list[float]:
        """Each charged round's sampling rate, in order (a copy, for the checkpoint)."""
        return list(self._rates)

    def compose(self, rate: float) -> None:
        """Charge one round sampled at ``rate`` (1: every site, no amplification)."""
        if not 0 < rate <= 1:
            raise ValueError(f"a round's sampling rate must be in (0, 1], got {rate}")
        self._rates.append(float(rate))
        self._epsilon = self._ahead.get(float(rate))
        self._ahead = {}

    def epsilon(self) -> float:
        if self._epsilon is None:
            self._epsilon = self._epsilon_of(self._rates)
        return self._epsilon

    def epsilon_if(self, rate: float) -> float:
        """The epsilon one more round at ``rate`` would make it; nothing is charged."""
        rate = float(rate)
        if rate not in self._ahead:
            self._ahead[rate] = self._epsilon_of([*self._rates, rate])
        return self._ahead[rate]

    def _epsilon_of(self, rates: Sequence[float]) -> float:
        if not rates:
            return 0.0
        if self.noise_multiplier == 0:
            return math.inf
        from dp_accounting import pld, rdp

        acc: dp_accounting.PrivacyAccountant
        if self.kind == "rdp":
            acc = rdp.RdpAccountant(orders=list(RDP_ORDERS))
        else:
            acc = pld.PLDAccountant()
        # Rounds of one rate composed as one count: the PLD accountant self-composes
        # them in one convolution instead of one per round.
        for rate, count in sorted(Counter(rates).items()):
            acc.compose(_event(self.noise_multiplier, rate), count)
        return float(acc.get_epsilon(self.delta))


def planned_epsilon(privacy: PrivacyConfig, rates: Sequence[float]) -> list[float]:
    """The epsilon after each of the planned rounds of ``rates`` (the dry run's), under
    ``privacy``'s noise multiplier, delta and accountant: central, or one site's own
    under local DP (each round at rate 1, noise multiplier sigma / 2)."""
    if not privacy.gaussian or privacy.noise_multiplier is None or privacy.target_delta is None:
        raise ValueError(
            "planned_epsilon needs privacy.mechanism gaussian (noise_multiplier, target_delta)"
        )
    acc = site_accountant(privacy) if privacy.local else central_accountant(privacy)
    out = []
    for r in rates:
        acc.compose(1.0 if privacy.local else r)
        out.append(acc.epsilon())
    return out


def central_accountant(privacy: PrivacyConfig, rates: Iterable[float] = ()) -> Accountant:
    """The server's accountant of a central DP run."""
    assert privacy.noise_multiplier is not None and privacy.target_delta is not None
    return Accountant.from_rates(
        privacy.noise_multiplier, privacy.target_delta, privacy.accountant, rates
    )


def site_accountant(privacy: PrivacyConfig, rounds: int = 0) -> Accountant:
    """A site's own accountant under local DP, after ``rounds`` uploads: replace-one
    sensitivity 2C, so a Gaussian of noise multiplier sigma / 2 a round, unsampled."""
    assert privacy.noise_multiplier is not None and privacy.target_delta is not None
    return Accountant.from_rates(
        privacy.noise_multiplier / 2, privacy.target_delta, privacy.accountant, [1.0] * rounds
    )
