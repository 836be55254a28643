"""The site sampler (server/sampling.py): how many sites a round draws, which ones, and
the quorum it closes with, from the experiment's fl.fraction_fit and fl.min_sites."""

from __future__ import annotations

from typing import Any

import pytest

from dvla.common.config import parse_config
from dvla.server.sampling import draw_round, draw_sites, draw_size, reopened_draw

SITES = [f"site-{i}" for i in range(10)]


def _exp(num_clients: int, seed: int = 0, **fl: Any) -> Any:
    return parse_config(
        {
            "name": "sampling",
            "backend": {"name": "numpy"},
            "data": {"partitioning": {"num_clients": num_clients, "seed": seed}},
            "fl": fl,
        }
    )


@pytest.mark.parametrize(
    ("pool", "fraction", "min_sites", "n"),
    [
        (4, 0.5, 1, 2),
        (3, 0.5, 1, 2),  # rounded up: Flower's int() draws 1
        (10, 0.3, 1, 3),  # 0.3 x 10 is 3.0000000000000004 in floats: still 3
        (10, 0.1, 2, 2),  # the minimum bound
        (10, 0.01, 1, 1),  # never 0
        (2, 0.5, 3, 2),  # never more than the pool
        (7, 1.0, 2, 7),
        (0, 0.5, 1, 0),
    ],
)
def test_the_fraction_is_rounded_up_and_bounded(
    pool: int, fraction: float, min_sites: int, n: int
) -> None:
    assert draw_size(pool, fraction, min_sites) == n


def test_min_sites_defaults_to_the_draw_of_a_full_federation() -> None:
    assert _exp(4, fraction_fit=0.5).min_sites == 2  # not K = 4: that drew every site
    assert _exp(4).min_sites == 4  # fraction 1.0: every site, as before
    assert _exp(10, fraction_fit=0.01).min_sites == 1
    assert _exp(4, fraction_fit=0.5, min_sites=3).min_sites == 3


def test_the_draw_is_seeded_by_the_experiment_and_the_round() -> None:
    exp = _exp(10, fraction_fit=0.3)
    draws = [draw_round(exp, r, SITES, ()) for r in range(1, 9)]
    assert all(len(d.sites) == 3 and d.pool_size == 10 and d.quorum == 3 for d in draws)
    assert all(d.sites <= set(SITES) for d in draws)
    # A restarted server (a new config object, the pool in another order) draws the same.
    again = _exp(10, fraction_fit=0.3)
    assert draws == [draw_round(again, r, reversed(SITES), ()) for r in range(1, 9)]
    assert len({d.sites for d in draws}) > 4  # the rounds differ
    other_seed = _exp(10, seed=1, fraction_fit=0.3)
    assert [d.sites for d in draws] != [
        draw_round(other_seed, r, SITES, ()).sites for r in range(1, 9)
    ]
    # Fixed across numpy versions and platforms: a SHA-256 ranking, frozen here.
    assert sorted(draws[0].sites) == ["site-0", "site-1", "site-5"]


def test_over_many_rounds_every_site_is_drawn_about_equally() -> None:
    counts = dict.fromkeys(SITES, 0)
    for r in range(1, 2001):
        for s in draw_sites(0, r, SITES, (), 0.3, 1).sites:
            counts[s] += 1
    # 600 draws per site expected; 5 sigma of the binomial is about 100.
    assert all(500 < c < 700 for c in counts.values()), counts


def test_a_pool_change_moves_only_the_sites_it_must() -> None:
    pool = SITES[:8]
    before = draw_sites(0, 5, pool, (), 0.5, 1)
    # A pool site that was not drawn leaves: n stays 4 of 7, the same sites are drawn.
    gone = sorted(set(pool) - before.sites)[0]
    after = draw_sites(0, 5, [s for s in pool if s != gone], (), 0.5, 1)
    assert after.sites == before.sites and after.pool_size == 7
    # A late site joins (9 -> n = 5): the draw grows by one site, keeping the others.
    joined = draw_sites(0, 5, [*pool, "site-late"], (), 0.5, 1)
    assert before.sites < joined.sites and len(joined.sites) == 5
    # A drawn site leaves: the next-ranked site takes its place.
    left = sorted(before.sites)[0]
    without = draw_sites(0, 5, [s for s in pool if s != left], (), 0.5, 1)
    assert len(without.sites) == 4 and len(without.sites & before.sites) == 3


def test_the_quorum_is_min_sites_or_the_draw_whichever_is_fewer() -> None:
    assert draw_sites(0, 1, SITES[:4], (), 1.0, 2).quorum == 2  # 4 drawn, 2 close a round
    assert draw_sites(0, 1, SITES[:4], (), 0.5, 1).quorum == 1
    small = draw_sites(0, 1, SITES[:1], (), 0.5, 3)  # a pool short of min_sites
    assert len(small.sites) == 1 and small.quorum == 1  # never more than were drawn


def test_carried_uploads_are_always_in_the_draw() -> None:
    plain = draw_sites(0, 2, SITES[:4], (), 0.5, 1)
    outsider = sorted(set(SITES[:4]) - plain.sites)[0]
    # Not live yet after a restart, but its upload for the round is on disk.
    live = [s for s in SITES[:4] if s != outsider]
    d = draw_sites(0, 2, live, [outsider], 0.5, 1)
    assert outsider in d.sites and len(d.sites) == 2 and d.pool_size == 4


def test_a_reopened_round_keeps_its_draw_and_takes_the_quorum_it_restarts_with() -> None:
    exp = _exp(4, fraction_fit=0.5)
    d = draw_round(exp, 3, SITES[:4], ())
    saved = d.record()
    assert saved == {"drawn": sorted(d.sites), "pool_size": 4, "quorum": 2}
    assert reopened_draw(exp, saved, ()) == d
    lowered = _exp(4, fraction_fit=0.5, min_sites=1)  # an operator let it close with one
    assert reopened_draw(lowered, saved, ()).quorum == 1
    # A selection of the previous version: a bare list of site ids.
    old = reopened_draw(_exp(4, min_sites=2), ["site-0", "site-1", "site-2"], ["site-9"])
    assert old.sites == {"site-0", "site-1", "site-2", "site-9"} and old.quorum == 2
    with pytest.raises(ValueError, match="not strings"):
        reopened_draw(exp, [1, 2], ())
