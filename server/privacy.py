"""Central differential privacy on the server: DP-FedAvg (McMahan et al., 2018) as a
Strategy wrapper, like Flower's DifferentialPrivacyServerSide{Fixed,Adaptive}Clipping.

Under ``privacy.mode: central`` each update is clipped to the L2 bound C (by the server,
through ``aggregate``'s clip_norm, unless the sites clip: secure aggregation, where the
server never sees an update), the n updates folded are weighted uniformly (1/n each: the
sensitivity of a sample-weighted mean is not C/n, a site with most of the samples moves
it by up to C), and the wrapped strategy sees the block mean plus N(0, 1) x sigma_u x C / n.
Without adaptive clipping sigma_u is privacy.noise_multiplier; with it the noise of the
clipped count takes its share of the round's budget and sigma_u =
(sigma^-2 - (2 sigma_b)^-2)^-1/2 (Andrew et al., 2021, Thm. 1: the centred count has
sensitivity 1/2), so the round stays a Gaussian of noise multiplier sigma.

The noise is a function of a secret 32-byte key (STATE/privacy/noise.key, 0600, created
once), the round and the block's first element. A server that crashes after folding and
before the round's checkpoint folds it again from its spools: it must release the same
noisy master, or the round's noise is averaged away and the round charged twice. The
fold guard's trial folds get the same noise for the same block for the same reason.
With ``secure_aggregation.noise: distributed`` the sites add the noise (client/privacy.py)
and the server adds none.

The accountant (common/accounting.py) is charged once per round folded, at the round's
sampling rate drawn / pool size; its rates and the clip norm are strategy scalars, so a
restarted server resumes them from the checkpoint. Under ``mode: local`` the sites clip
and noise; the server keeps the bound on any site's epsilon (one upload a round at most)
for the budget and the report, and the largest epsilon the sites reported.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common.accounting import Accountant, central_accountant, site_accountant
from dvla.common.atomic import create_secret_once
from dvla.common.config import ExperimentConfig, PrivacyConfig
from dvla.common.round_config import ConfigValue
from dvla.common.state_layout import StateLayout
from dvla.server.metrics import ServerMetrics
from dvla.server.sampling import draw_size
from dvla.server.strategy import BlockUpdates, Strategy

log = structlog.get_logger("dvla.server")

KEY_BYTES = 32
_MODEL_NOISE, _COUNT_NOISE = 0, 1  # spawn-key streams of a round's noise


def noise_key_path(state_dir: Path) -> Path:
    return StateLayout(state_dir).privacy / "noise.key"


def noise_key(state_dir: Path) -> bytes:
    """The server's secret noise key, created once (0600, atomically: written to a
    temporary and linked into place, so two servers racing read the same key)."""
    path = noise_key_path(state_dir)
    with contextlib.suppress(FileNotFoundError):
        return _read_key(path)
    create_secret_once(path, os.urandom(KEY_BYTES))
    return _read_key(path)


def _read_key(path: Path) -> bytes:
    key = path.read_bytes()
    if len(key) != KEY_BYTES:
        raise ValueError(
            f"{path} holds {len(key)} bytes, a noise key is {KEY_BYTES}: a torn or foreign "
            "file; the released models' noise depends on it, so it is not replaced "
            "silently (move it away to start a new run)"
        )
    return key


def update_noise_multiplier(privacy: PrivacyConfig) -> float:
    """sigma_u, the update noise's multiplier (the module's docstring)."""
    sigma = privacy.noise_multiplier or 0.0
    a = privacy.adaptive_clipping
    if a is None or sigma == 0:
        return sigma
    rest = sigma**-2 - (2 * a.count_noise_multiplier) ** -2
    if rest <= 0:
        raise ValueError(
            f"privacy.adaptive_clipping.count_noise_multiplier {a.count_noise_multiplier} "
            f"leaves no budget for the update's noise: it must exceed noise_multiplier / 2 "
            f"({sigma / 2})"
        )
    return float(rest**-0.5)


def _normals(key: bytes, spawn: tuple[int, ...], n: int) -> np.ndarray:
    ss = np.random.SeedSequence(int.from_bytes(key, "big"), spawn_key=spawn)
    return np.random.Generator(np.random.PCG64(ss)).standard_normal(n, dtype=np.float32)


class _NoisyBlock:
    """A block's updates as the wrapped strategy sees them: the mean noised."""

    def __init__(self, inner: BlockUpdates, noise: np.ndarray | None) -> None:
        self._inner = inner
        self._noise = noise
        self.weights = inner.weights
        self.start, self.stop, self.scope_numel = inner.start, inner.stop, inner.scope_numel

    def mean(self) -> np.ndarray:
        m = self._inner.mean()
        if self._noise is not None:
            m += self._noise
        return m

    def stack(self) -> np.ndarray:
        raise TypeError(
            "differential privacy noises the round's mean; a strategy that reads every "
            "site's update (stack) has no bounded sensitivity (the config refuses it)"
        )


class DPStrategy:
    """``inner`` with central DP (the module's docstring); ``key``: the noise key."""

    def __init__(self, inner: Strategy, privacy: PrivacyConfig, key: bytes) -> None:
        if not privacy.gaussian or privacy.clip_norm is None:
            raise ValueError("DPStrategy needs privacy.mechanism gaussian with a clip_norm")
        self.inner = inner
        self.privacy = privacy
        self.name = inner.name
        self.state_names = inner.state_names
        self._key = key
        self.clip_norm = float(privacy.clip_norm)
        self.sigma_update = update_noise_multiplier(privacy)
        self.accountant = self._accountant([])
        self._round = 0

    def _accountant(self, rates: Sequence[float]) -> Accountant:
        p = self.privacy
        if p.local:
            return site_accountant(p, len(rates))
        return central_accountant(p, rates)

    # ------------------------------------------------------------- what folds how
    @property
    def uniform(self) -> bool:
        """Updates weighted 1/n (central DP), not by their samples."""
        return self.privacy.central

    @property
    def server_clip(self) -> float | None:
        """The bound the server clips each update to (None: the sites clip)."""
        return None if self.privacy.sites_clip else self.clip_norm

    @property
    def server_noise(self) -> bool:
        s = self.privacy.secure_aggregation
        return self.privacy.central and not (s is not None and s.noise == "distributed")

    def noise(self, round: int, start: int, n: int, num_updates: int) -> np.ndarray:
        """Round ``round``'s noise of elements [start, start + n) of the mean of
        ``num_updates`` uniformly weighted updates, float32 (also for the secure
        aggregation path, which noises the unmasked sum's mean itself)."""
        z = _normals(self._key, (round, _MODEL_NOISE, start), n)
        z *= np.float32(self.sigma_update * self.clip_norm / max(1, num_updates))
        return z

    # ------------------------------------------------------------- Strategy
    def configure_round(self, round: int) -> dict[str, ConfigValue]:
        return self.inner.configure_round(round)

    def begin_round(self, round: int) -> None:
        self._round = round  # each (trial) fold draws its noise from the start again
        self.inner.begin_round(round)

    def apply(
        self, master: np.ndarray, updates: BlockUpdates, state: dict[str, np.ndarray]
    ) -> None:
        noise = None
        if self.server_noise and self.sigma_update > 0:
            noise = self.noise(
                self._round, updates.start, updates.stop - updates.start, len(updates.weights)
            )
        self.inner.apply(master, _NoisyBlock(updates, noise), state)

    def scalar_state(self) -> dict[str, Any]:
        dp = {"clip_norm": self.clip_norm, "rates": self.accountant.rates}
        return {**self.inner.scalar_state(), "privacy": dp}

    def load_scalar_state(self, state: dict[str, Any]) -> None:
        state = dict(state)
        dp = state.pop("privacy", None) or {}
        self.inner.load_scalar_state(state)
        self.clip_norm = float(dp.get("clip_norm", self.privacy.clip_norm))
        self.accountant = self._accountant([float(r) for r in dp.get("rates", [])])

    # ------------------------------------------------------------- after the fold
    def next_rate(self, drawn: int, pool_size: int) -> float:
        """The accountant's rate of a round of ``drawn`` of ``pool_size`` sites (a
        site's own under local DP: 1, it knows it was drawn)."""
        return 1.0 if self.privacy.local else min(1.0, drawn / max(1, pool_size))

    def budget_refusal(self, rate: float) -> str | None:
        """Why the next round, at ``rate``, may not run (None: it may)."""
        target = self.privacy.target_epsilon
        if target is None:
            return None
        after = self.accountant.epsilon_if(rate)
        if after <= target:
            return None
        return (
            f"privacy budget reached: round {len(self.accountant.rates) + 1} would make "
            f"epsilon {after:.4g} > privacy.target_epsilon {target:g} (now "
            f"{self.accountant.epsilon():.4g} at delta {self.accountant.delta:g})"
        )

    def finish_round(
        self,
        round: int,
        drawn: int,
        pool_size: int,
        norms: Sequence[float] | None,
        local_epsilons: Sequence[float] = (),
    ) -> dict[str, Any]:
        """Charge round ``round`` (folded: ``norms`` of its folded updates, None where
        the server never saw them), move the clip norm, and return the round's
        ``privacy`` row of rounds.jsonl."""
        p = self.privacy
        used = self.clip_norm
        rate = self.next_rate(drawn, pool_size)
        self.accountant.compose(rate)
        if p.adaptive_clipping is not None and norms:
            self._adapt(round, norms)
        elif p.adaptive_clipping is not None:
            # The sites clip (secure aggregation): the server has no norms to count.
            log.warning("privacy.clip_not_adapted", round=round, clip_norm=self.clip_norm)
        row: dict[str, Any] = {
            "mechanism": p.mechanism,
            "mode": p.mode,
            "accountant": p.accountant,
            "noise_multiplier": p.noise_multiplier,
            "clip_norm": used,
            "sampling_rate": rate,
            "epsilon": self.accountant.epsilon(),
            "delta": self.accountant.delta,
        }
        if p.adaptive_clipping is not None:
            row["next_clip_norm"] = self.clip_norm
        if local_epsilons:
            row["local_epsilon"] = max(local_epsilons)
        return row

    def _adapt(self, round: int, norms: Sequence[float]) -> None:
        """C <- C exp(-lr (b~ - q)), b~ the noised fraction of updates within C."""
        a = self.privacy.adaptive_clipping
        assert a is not None
        n = len(norms)
        within = sum(1 for x in norms if x <= self.clip_norm)
        z = float(_normals(self._key, (round, _COUNT_NOISE), 1)[0])
        b = (within + z * a.count_noise_multiplier) / n
        self.clip_norm = float(
            self.clip_norm * math.exp(-a.learning_rate * (b - a.target_quantile))
        )


def build_privacy(exp: ExperimentConfig, inner: Strategy, state_dir: Path) -> DPStrategy | None:
    """The wrapper of ``exp``'s privacy over ``inner`` (None: no Gaussian mechanism)."""
    p = exp.privacy
    if not p.gaussian:
        return None
    key = noise_key(state_dir) if p.central else b"\0" * KEY_BYTES
    return DPStrategy(inner, p, key)


def charge_round(
    dp: DPStrategy,
    round: int,
    drawn: int,
    pool_size: int,
    folded: Sequence[str],
    norms: dict[str, float],
    site_metrics: dict[str, dict[str, float]],
    metrics: ServerMetrics,
) -> dict[str, Any]:
    """The coordinator's part after a fold: charge the round, set the gauges, and return
    its ``privacy`` row (``site_metrics``: each folded site's upload metrics, whose
    ``ldp_epsilon`` a local-DP site reports)."""
    seen = [norms[s] for s in folded if s in norms]
    row = dp.finish_round(
        round,
        drawn,
        pool_size,
        seen if len(seen) == len(folded) else None,
        [m["ldp_epsilon"] for s, m in site_metrics.items() if "ldp_epsilon" in m],
    )
    metrics.privacy_epsilon.set(row["epsilon"])
    metrics.privacy_clip_norm.set(row["clip_norm"])
    log.info(
        "privacy.charged",
        round=round,
        epsilon=row["epsilon"],
        delta=row["delta"],
        sampling_rate=row["sampling_rate"],
        clip_norm=row["clip_norm"],
    )
    return row


def next_round_refusal(
    dp: DPStrategy, round: int, live: int | None, exp: ExperimentConfig
) -> str | None:
    """Why round ``round`` may not open under the privacy budget (None: it may), at the
    rate a draw from ``live`` sites would have (server/sampling.py; None: the lowest
    rate of any pool up to data.partitioning.num_clients, before the sites are in);
    logged."""
    if dp.privacy.target_epsilon is None:
        return None
    ff, least = exp.fl.fraction_fit, exp.min_sites
    if live is None:
        pools = range(1, exp.num_clients + 1)
        rate = min(dp.next_rate(draw_size(p, ff, least), p) for p in pools)
    else:
        pool = max(1, live)
        rate = dp.next_rate(draw_size(pool, ff, least), pool)
    reason = dp.budget_refusal(rate)
    if reason is not None:
        log.warning(
            "privacy.budget_reached",
            round=round,
            epsilon=dp.accountant.epsilon(),
            target_epsilon=dp.privacy.target_epsilon,
            reason=reason,
        )
    return reason
