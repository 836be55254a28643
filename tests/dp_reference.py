"""(epsilon, delta) of DP-FedAvg rounds computed independently of decent-vla's accountant
(common/accounting.py wraps Google's dp-accounting): the RDP of the Poisson-subsampled
Gaussian at integer orders by the binomial expansion (Mironov, Talwar and Zhang, 2019,
Sec. 3.3), converted to (epsilon, delta) as dp-accounting's RDP accountant converts it
(Canonne, Kamath and Steinke 2020, Prop. 12 / Asoodeh et al.). The tests check the
epsilon a run records against this."""

from __future__ import annotations

import math

# The orders decent-vla's RDP accountant uses (integers only: fractional orders need
# dp-accounting's series), stated here again rather than imported.
ORDERS = (*range(2, 65), 128, 256, 512)


def _logsumexp(xs: list[float]) -> float:
    m = max(xs)
    return m + math.log(sum(math.exp(x - m) for x in xs))


def _rdp(q: float, sigma: float, alpha: int) -> float:
    """RDP of order ``alpha`` of one round: log(A_alpha) / (alpha - 1), A_alpha =
    sum_k C(alpha, k) (1 - q)^(alpha - k) q^k exp((k^2 - k) / (2 sigma^2))."""
    if q == 1:
        return alpha / (2 * sigma**2)
    terms = []
    for k in range(alpha + 1):
        log_binom = math.lgamma(alpha + 1) - math.lgamma(k + 1) - math.lgamma(alpha - k + 1)
        terms.append(
            log_binom
            + (alpha - k) * math.log1p(-q)
            + k * math.log(q)
            + (k * k - k) / (2 * sigma**2)
        )
    return _logsumexp(terms) / (alpha - 1)


def epsilon(rates: list[float], sigma: float, delta: float) -> float:
    """min over the orders of rdp + log(1 - 1/a) - log(delta a) / (a - 1), 0 where the KL
    bound already gives delta (delta^2 + expm1(-rdp) > 0)."""
    best = math.inf
    for a in ORDERS:
        r = sum(_rdp(q, sigma, a) for q in rates)
        if delta**2 + math.expm1(-r) > 0:
            eps = 0.0
        else:
            eps = r + math.log1p(-1 / a) - math.log(delta * a) / (a - 1)
        best = min(best, eps)
    return max(0.0, best)
