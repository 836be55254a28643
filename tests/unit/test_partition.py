"""Client partitions: the paper's K=8 round robin on a LIBERO-shaped table, determinism,
the seeded schemes, validation and the manifest's integrity checks."""

from __future__ import annotations

import json
import math

import pytest

from dvla.common.config import PartitionConfig
from dvla.common.partition import (
    EpisodeInfo,
    ManifestError,
    PartitionManifest,
    partition,
    site_id,
)

# Episodes per task of a LIBERO-shaped table, tasks in suite order (spatial 0-9, object
# 10-19, goal 20-29, long 30-39). The suites are nominally 50 demos per task; the suite
# totals here are those of the filtered LIBERO release (432, 454, 428, 379 = 1,693), and
# the per-task counts were picked so the K=8 round-robin clients get 203..225 episodes,
# both ends reached, as the paper reports.
TASK_EPISODES = [
    46, 47, 49, 43, 50, 44, 44, 33, 38, 38,
    40, 50, 41, 43, 46, 43, 48, 50, 48, 45,
    43, 34, 37, 50, 50, 43, 36, 46, 46, 43,
    42, 33, 43, 30, 36, 35, 32, 49, 34, 45,
]  # fmt: skip
NUM_TASKS = 40
NUM_EPISODES = 1_693
NUM_FRAMES = 273_465


def libero_table() -> list[EpisodeInfo]:
    """1,693 episodes, 273,465 frames; lengths vary, episode order interleaves tasks."""
    tasks = [t for t, n in enumerate(TASK_EPISODES) for _ in range(n)]
    # Interleave so episode index order is not task order (as in a real dataset).
    order = sorted(range(len(tasks)), key=lambda i: (i * 7919) % len(tasks))
    base, extra = divmod(NUM_FRAMES, NUM_EPISODES)
    frames = [base + (1 if i < extra else 0) for i in range(NUM_EPISODES)]
    for i in range(0, NUM_EPISODES - 1, 2):  # +d/-d pairs keep the total exact
        d = (i // 2) % 60
        frames[i] += d
        frames[i + 1] -= d
    return [
        EpisodeInfo(index=idx, tasks=(tasks[j],), num_frames=frames[idx])
        for idx, j in enumerate(order)
    ]


@pytest.fixture(scope="module")
def table() -> list[EpisodeInfo]:
    eps = libero_table()
    assert len(eps) == NUM_EPISODES
    assert sum(e.num_frames for e in eps) == NUM_FRAMES
    assert len({e.tasks[0] for e in eps}) == NUM_TASKS
    return eps


def cfg(**kw: object) -> PartitionConfig:
    return PartitionConfig.model_validate(kw)


def test_paper_round_robin_k8(table: list[EpisodeInfo]) -> None:
    m = partition(table, NUM_TASKS, cfg(scheme="task_round_robin", num_clients=8))
    assert [c.site_id for c in m.clients] == [f"site-{k}" for k in range(8)]
    for k, c in enumerate(m.clients):
        assert c.tasks == (k, k + 8, k + 16, k + 24, k + 32)
        assert 203 <= c.num_episodes <= 225
        assert c.episodes == tuple(sorted(c.episodes))
    sizes = [c.num_episodes for c in m.clients]
    assert (min(sizes), max(sizes)) == (203, 225)
    owned = [t for c in m.clients for t in c.tasks]
    assert sorted(owned) == list(range(NUM_TASKS))  # disjoint and covering
    assigned = [e for c in m.clients for e in c.episodes]
    assert sorted(assigned) == list(range(NUM_EPISODES))  # each episode exactly once
    assert sum(c.num_frames for c in m.clients) == NUM_FRAMES
    task_of = {e.index: e.tasks[0] for e in table}
    for c in m.clients:
        assert {task_of[e] for e in c.episodes} == set(c.tasks)


def test_centralized_is_one_client_with_everything(table: list[EpisodeInfo]) -> None:
    m = partition(table, NUM_TASKS, cfg(num_clients=1))
    assert m.clients[0].tasks == tuple(range(NUM_TASKS))
    assert m.clients[0].num_episodes == NUM_EPISODES


def test_task_names_follow_tasks(table: list[EpisodeInfo]) -> None:
    names = [f"task {t}" for t in range(NUM_TASKS)]
    m = partition(table, NUM_TASKS, cfg(num_clients=8), task_names=names)
    assert m.client("site-3").task_names == ("task 3", "task 11", "task 19", "task 27", "task 35")
    assert json.loads(m.to_json())["clients"][3]["task_names"][0] == "task 3"
    with pytest.raises(ValueError, match="39 names for num_tasks=40"):
        partition(table, NUM_TASKS, cfg(num_clients=8), task_names=names[:-1])


@pytest.mark.parametrize("scheme", ["task_round_robin", "iid", "dirichlet"])
def test_same_seed_same_bytes(table: list[EpisodeInfo], scheme: str) -> None:
    c = cfg(scheme=scheme, num_clients=8, seed=3, alpha=0.5, val_fraction=0.1)
    a, b = partition(table, NUM_TASKS, c), partition(list(reversed(table)), NUM_TASKS, c)
    assert a.to_json() == b.to_json()  # input order does not matter either
    assert a.sha256 == b.sha256


@pytest.mark.parametrize("scheme", ["iid", "dirichlet"])
def test_seeded_schemes_change_with_the_seed(table: list[EpisodeInfo], scheme: str) -> None:
    a = partition(table, NUM_TASKS, cfg(scheme=scheme, num_clients=8, seed=0, alpha=0.5))
    b = partition(table, NUM_TASKS, cfg(scheme=scheme, num_clients=8, seed=1, alpha=0.5))
    assert [c.episodes for c in a.clients] != [c.episodes for c in b.clients]
    assert a.to_json() != b.to_json()


def test_round_robin_assignment_ignores_the_seed(table: list[EpisodeInfo]) -> None:
    a = partition(table, NUM_TASKS, cfg(num_clients=8, seed=0))
    b = partition(table, NUM_TASKS, cfg(num_clients=8, seed=1))
    assert [c.episodes for c in a.clients] == [c.episodes for c in b.clients]


def test_iid_deals_evenly(table: list[EpisodeInfo]) -> None:
    m = partition(table, NUM_TASKS, cfg(scheme="iid", num_clients=8))
    sizes = [c.num_episodes for c in m.clients]
    assert max(sizes) - min(sizes) <= 1
    assert sorted(e for c in m.clients for e in c.episodes) == list(range(NUM_EPISODES))


def test_dirichlet_skew_follows_alpha(table: list[EpisodeInfo]) -> None:
    skewed = partition(table, NUM_TASKS, cfg(scheme="dirichlet", num_clients=8, alpha=0.1))
    even = partition(table, NUM_TASKS, cfg(scheme="dirichlet", num_clients=8, alpha=100.0))
    assert sorted(e for c in skewed.clients for e in c.episodes) == list(range(NUM_EPISODES))
    # Small alpha: each client sees few tasks; large alpha: nearly all of them.
    assert sum(len(c.tasks) for c in skewed.clients) < sum(len(c.tasks) for c in even.clients)
    assert all(len(c.tasks) >= 35 for c in even.clients)
    assert skewed.alpha == 0.1 and json.loads(skewed.to_json())["alpha"] == 0.1


def test_dirichlet_empty_client_is_a_clear_error() -> None:
    eps = [EpisodeInfo(i, (0,), 10) for i in range(3)]
    with pytest.raises(ValueError, match=r"left site-\d.* no episodes.*raise partitioning.alpha"):
        partition(eps, 1, cfg(scheme="dirichlet", num_clients=8, alpha=0.5))


def test_explicit(table: list[EpisodeInfo]) -> None:
    m = partition(
        table, NUM_TASKS, cfg(scheme="explicit", num_clients=2, clients=[[5, 1, 3], [0, 39]])
    )
    assert m.client("site-0").tasks == (1, 3, 5)
    assert m.client("site-1").tasks == (0, 39)
    total = sum(TASK_EPISODES[t] for t in (0, 1, 3, 5, 39))
    assert sum(c.num_episodes for c in m.clients) == total  # unlisted tasks are left out
    assert m.dataset_episodes == NUM_EPISODES


@pytest.mark.parametrize(
    ("clients", "message"),
    [
        (
            [[0, 1], [1, 2]],
            r"task 1 is listed by partitioning.clients\[1\] and "
            r"partitioning.clients\[0\]; each task belongs to at most one",
        ),
        ([[0, 0], [2]], r"task 0 is listed by partitioning.clients\[0\] twice"),
        ([[0], [40]], r"partitioning.clients\[1\] lists task 40; valid task indices are 0..39"),
        ([[0], [-1]], r"lists task -1; valid task indices are 0..39"),
        ([[0], []], r"left site-1 with no episodes"),
    ],
)
def test_explicit_validation(
    table: list[EpisodeInfo], clients: list[list[int]], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        partition(table, NUM_TASKS, cfg(scheme="explicit", num_clients=2, clients=clients))


def test_more_clients_than_tasks(table: list[EpisodeInfo]) -> None:
    with pytest.raises(ValueError, match=r"num_clients is 41 .* 40 tasks; use num_clients <= 40"):
        partition(table, NUM_TASKS, cfg(num_clients=41))


@pytest.mark.parametrize(
    ("episodes", "message"),
    [
        ([EpisodeInfo(0, (40,), 5)], r"episode 0 has task index 40; valid task indices are 0..39"),
        ([EpisodeInfo(0, (1,), 5), EpisodeInfo(0, (2,), 5)], r"episode index 0 appears twice"),
        ([EpisodeInfo(0, (), 5)], r"episode 0 has no task"),
    ],
)
def test_episode_table_validation(episodes: list[EpisodeInfo], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        partition(episodes, NUM_TASKS, cfg(num_clients=1))


def test_val_split_is_disjoint_seeded_and_sized(table: list[EpisodeInfo]) -> None:
    frames = {e.index: e.num_frames for e in table}
    a = partition(table, NUM_TASKS, cfg(num_clients=8, val_fraction=0.1, seed=0))
    for c in a.clients:
        assert set(c.val_episodes) <= set(c.episodes)
        assert not set(c.val_episodes) & set(c.train_episodes)
        assert sorted(c.val_episodes + c.train_episodes) == list(c.episodes)
        assert len(c.val_episodes) == math.floor(0.1 * c.num_episodes + 0.5)  # half up
        assert c.num_train_frames == sum(frames[e] for e in c.train_episodes)
    again = partition(table, NUM_TASKS, cfg(num_clients=8, val_fraction=0.1, seed=0))
    other = partition(table, NUM_TASKS, cfg(num_clients=8, val_fraction=0.1, seed=1))
    assert [c.val_episodes for c in again.clients] == [c.val_episodes for c in a.clients]
    assert [c.val_episodes for c in other.clients] != [c.val_episodes for c in a.clients]


def test_val_split_edge_sizes() -> None:
    two = [EpisodeInfo(i, (0,), 10) for i in range(2)]
    c = partition(two, 1, cfg(num_clients=1, val_fraction=0.01)).clients[0]
    assert len(c.val_episodes) == 1 and len(c.train_episodes) == 1  # at least one of each
    one = partition(two[:1], 1, cfg(num_clients=1, val_fraction=0.5)).clients[0]
    assert one.val_episodes == () and one.train_episodes == (0,)
    none = partition(two, 1, cfg(num_clients=1)).clients[0]
    assert none.val_episodes == () and none.num_train_frames == 20


def test_json_round_trip_and_shape(table: list[EpisodeInfo]) -> None:
    m = partition(table, NUM_TASKS, cfg(scheme="iid", num_clients=8, seed=7, val_fraction=0.2))
    text = m.to_json()
    data = json.loads(text)
    assert text == json.dumps(data, sort_keys=True, separators=(",", ":"))
    assert (data["scheme"], data["seed"], data["num_clients"]) == ("iid", 7, 8)
    assert data["dataset"] == {
        "num_tasks": 40,
        "num_episodes": NUM_EPISODES,
        "num_frames": NUM_FRAMES,
    }
    assert data["sha256"] == m.sha256 and len(m.sha256) == 64
    assert len({c["sha256"] for c in data["clients"]}) == 8
    for entry, c in zip(data["clients"], m.clients, strict=True):
        assert entry["train_episodes"] == list(c.train_episodes)  # readable without the class
    back = PartitionManifest.from_json(text)
    assert back == m and back.to_json() == text
    assert back.client(site_id(5)).val_episodes == m.clients[5].val_episodes


def test_from_json_rejects_edits(table: list[EpisodeInfo]) -> None:
    m = partition(table, NUM_TASKS, cfg(num_clients=8))
    data = json.loads(m.to_json())
    data["clients"][2]["episodes"] = data["clients"][2]["episodes"][1:]
    with pytest.raises(ManifestError, match="entry site-2 does not match its sha256"):
        PartitionManifest.from_json(json.dumps(data))
    data = json.loads(m.to_json())
    data["clients"][0]["train_episodes"].append(data["clients"][1]["episodes"][0])
    with pytest.raises(ManifestError, match="entry site-0 does not match"):
        PartitionManifest.from_json(json.dumps(data))
    data = json.loads(m.to_json())
    data["extra"] = 1
    with pytest.raises(ManifestError, match="differs from what this version writes"):
        PartitionManifest.from_json(json.dumps(data))
    data = json.loads(m.to_json())
    data["seed"] = 5
    with pytest.raises(ManifestError, match="total sha256 does not match"):
        PartitionManifest.from_json(json.dumps(data))
    data = json.loads(m.to_json())
    del data["dataset"]
    with pytest.raises(ManifestError, match="malformed"):
        PartitionManifest.from_json(json.dumps(data))
    with pytest.raises(ManifestError, match="malformed"):
        PartitionManifest.from_json(m.to_json()[:-10])
    with pytest.raises(ManifestError, match="format"):
        PartitionManifest.from_json(json.dumps({**json.loads(m.to_json()), "format": "x"}))


def test_client_lookup_lists_valid_ids(table: list[EpisodeInfo]) -> None:
    m = partition(table, NUM_TASKS, cfg(num_clients=2))
    with pytest.raises(KeyError, match="valid site ids: site-0, site-1"):
        m.client("site-9")
