"""Deterministic client partitions of a dataset's episodes.

A partition gives each episode to at most one client (``site-0``, ``site-1``, ...) and
holds out a seeded share of each client's episodes for the offline validation metric.
The manifest is the audit record of the split (the "audited partition manifest" of the
paper's benchmark figure, Sec. IV-B): its JSON is byte-for-byte the same for the same
inputs, and every client entry and the whole carry a SHA-256, so a site, the server and a
reader of a run directory can check that they used one split.

Schemes (``PartitionConfig.scheme``):

- ``task_round_robin``: client k owns tasks k, k+K, k+2K, ... and all their episodes (the
  paper's reference split, Sec. IV-B). It is seed-independent by definition; the seed
  only drives the validation hold-out.
- ``iid``: the episodes shuffled with the seed and dealt out like cards (sizes differ by
  at most one).
- ``dirichlet``: per task, the task's episodes are shuffled and cut across the clients in
  Dirichlet(alpha) proportions; small alpha gives each task to few clients.
- ``explicit``: ``clients`` lists the task indices of each client; episodes of tasks no
  client lists are left out of the federation.
- ``site_owned``: no split and no manifest; every site brings its own dataset (the
  multi-lab case) and the server checks its declared features (``common/shard.py``).

An episode belongs to its first task (every LIBERO episode has exactly one).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvla.common.config import ExperimentConfig, PartitionConfig

MANIFEST_FORMAT = "dvla.partition/v1"


@dataclass(frozen=True, slots=True)
class EpisodeInfo:
    index: int  # episode index in the dataset
    tasks: tuple[int, ...]  # task indices of the episode (LIBERO: exactly one)
    num_frames: int


def site_id(k: int) -> str:
    """The site id of client k (0-based), the name the manifest and the daemons share."""
    return f"site-{k}"


def experiment_sites(exp: ExperimentConfig) -> list[str]:
    """The experiment's site ids: ``fl.sites`` where it names them, else site-0 .. site-K-1
    (the partition's names)."""
    return list(exp.fl.sites) if exp.fl.sites else [site_id(k) for k in range(exp.num_clients)]


def _canonical(obj: Any) -> str:
    # Sorted keys and fixed separators: the bytes, and so the hashes, depend only on content.
    return json.dumps(
        obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )


def _sha256(obj: Any) -> str:
    return hashlib.sha256(_canonical(obj).encode()).hexdigest()


class ManifestError(ValueError):
    """A partition manifest that cannot be trusted: malformed, edited or of another format."""


@dataclass(frozen=True, slots=True)
class ClientPartition:
    """One client's share of the dataset."""

    site_id: str
    tasks: tuple[int, ...]  # sorted task indices the client owns
    task_names: tuple[str, ...] | None  # aligned with tasks; None when none were given
    episodes: tuple[int, ...]  # sorted episode indices, train and val together
    val_episodes: tuple[int, ...]  # sorted; a subset of episodes
    num_frames: int  # frames of all the client's episodes
    num_train_frames: int  # frames of the train episodes (the aggregation weight's base)
    sha256: str  # of the entry's other fields, see body()

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def train_episodes(self) -> tuple[int, ...]:
        val = set(self.val_episodes)
        return tuple(e for e in self.episodes if e not in val)

    def body(self) -> dict[str, Any]:
        """The hashed content of the entry (everything but sha256)."""
        return {
            "site_id": self.site_id,
            "tasks": list(self.tasks),
            "task_names": None if self.task_names is None else list(self.task_names),
            "episodes": list(self.episodes),
            "val_episodes": list(self.val_episodes),
            # Redundant with episodes - val_episodes, written out so that a reader of the raw
            # JSON cannot train on the hold-out by taking `episodes`.
            "train_episodes": list(self.train_episodes),
            "num_episodes": self.num_episodes,
            "num_frames": self.num_frames,
            "num_train_frames": self.num_train_frames,
        }

    def to_dict(self) -> dict[str, Any]:
        return {**self.body(), "sha256": self.sha256}


@dataclass(frozen=True, slots=True)
class PartitionManifest:
    scheme: str
    seed: int
    alpha: float | None  # dirichlet only
    val_fraction: float
    num_tasks: int  # of the dataset
    dataset_episodes: int  # episodes in the dataset, assigned or not
    dataset_frames: int
    clients: tuple[ClientPartition, ...]

    @property
    def num_clients(self) -> int:
        return len(self.clients)

    def client(self, site: str) -> ClientPartition:
        for c in self.clients:
            if c.site_id == site:
                return c
        raise KeyError(
            f"no client {site!r} in the partition; valid site ids: "
            f"{', '.join(c.site_id for c in self.clients)}"
        )

    def _body(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "scheme": self.scheme,
            "seed": self.seed,
            "alpha": self.alpha,
            "val_fraction": self.val_fraction,
            "num_clients": self.num_clients,
            "dataset": {
                "num_tasks": self.num_tasks,
                "num_episodes": self.dataset_episodes,
                "num_frames": self.dataset_frames,
            },
            "clients": [c.to_dict() for c in self.clients],
        }

    @property
    def sha256(self) -> str:
        """The total hash: covers the header and every client entry with its hash."""
        return _sha256(self._body())

    def to_json(self) -> str:
        return _canonical({**self._body(), "sha256": self.sha256})

    @classmethod
    def from_json(cls, text: str) -> PartitionManifest:
        """Parse and verify a manifest; a hash that does not match its content is an error."""
        try:
            data = json.loads(text)
            if not isinstance(data, dict):
                raise ManifestError(
                    f"partition manifest is a JSON object, got {type(data).__name__}"
                )
            manifest = _manifest_from_dict(data)
        except ManifestError:
            raise
        except (KeyError, TypeError, ValueError) as err:
            raise ManifestError(
                f"partition manifest is malformed ({type(err).__name__}: "
                f"{err}); expected what PartitionManifest.to_json writes"
            ) from None
        if data.get("sha256") != manifest.sha256:
            raise ManifestError(
                "partition manifest total sha256 does not match its content "
                "(the file was edited or truncated); regenerate it"
            )
        if _canonical(data) != manifest.to_json():
            raise ManifestError(
                "partition manifest differs from what this version writes (unexpected "
                "keys or values); regenerate it with PartitionManifest.to_json"
            )
        return manifest


def _manifest_from_dict(data: dict[str, Any]) -> PartitionManifest:
    if data.get("format") != MANIFEST_FORMAT:
        raise ManifestError(
            f"partition manifest has format {data.get('format')!r}; "
            f"this version reads {MANIFEST_FORMAT!r}"
        )
    clients = []
    for entry in data["clients"]:
        names = entry["task_names"]
        client = ClientPartition(
            site_id=str(entry["site_id"]),
            tasks=tuple(entry["tasks"]),
            task_names=None if names is None else tuple(names),
            episodes=tuple(entry["episodes"]),
            val_episodes=tuple(entry["val_episodes"]),
            num_frames=int(entry["num_frames"]),
            num_train_frames=int(entry["num_train_frames"]),
            sha256=str(entry["sha256"]),
        )
        # The hash covers the stored fields; the dict comparison covers the derived ones.
        if _sha256(client.body()) != client.sha256 or entry != client.to_dict():
            raise ManifestError(
                f"partition manifest entry {client.site_id} does not match "
                "its sha256 (the file was edited); regenerate it"
            )
        clients.append(client)
    ds = data["dataset"]
    return PartitionManifest(
        scheme=str(data["scheme"]),
        seed=int(data["seed"]),
        alpha=data["alpha"],
        val_fraction=float(data["val_fraction"]),
        num_tasks=int(ds["num_tasks"]),
        dataset_episodes=int(ds["num_episodes"]),
        dataset_frames=int(ds["num_frames"]),
        clients=tuple(clients),
    )


# ---------------------------------------------------------------------------- schemes
def _episodes_by_task(episodes: Sequence[EpisodeInfo], num_tasks: int) -> list[list[int]]:
    """Sorted episode indices of each task, after checking the episode table."""
    if num_tasks < 1:
        raise ValueError(f"num_tasks is {num_tasks}; a dataset to partition has >= 1 task")
    by_task: list[list[int]] = [[] for _ in range(num_tasks)]
    seen: set[int] = set()
    for ep in episodes:
        if ep.index in seen:
            raise ValueError(
                f"episode index {ep.index} appears twice in the episode table; "
                "each episode is listed once"
            )
        seen.add(ep.index)
        if not ep.tasks:
            raise ValueError(f"episode {ep.index} has no task; every episode needs one")
        task = ep.tasks[0]
        if not 0 <= task < num_tasks:
            raise ValueError(
                f"episode {ep.index} has task index {task}; valid task indices "
                f"are 0..{num_tasks - 1} (num_tasks={num_tasks})"
            )
        by_task[task].append(ep.index)
    return [sorted(eps) for eps in by_task]


def _round_robin(num_tasks: int, k: int) -> list[list[int]]:
    if k > num_tasks:
        raise ValueError(
            f"task_round_robin gives each client at least one whole task, but "
            f"num_clients is {k} and the dataset has {num_tasks} tasks; use "
            f"num_clients <= {num_tasks}, or scheme iid or dirichlet"
        )
    return [list(range(c, num_tasks, k)) for c in range(k)]


def _explicit(cfg: PartitionConfig, num_tasks: int) -> list[list[int]]:
    if cfg.clients is None or len(cfg.clients) != cfg.num_clients:
        got = "none" if cfg.clients is None else str(len(cfg.clients))
        raise ValueError(
            f"scheme explicit needs partitioning.clients with one task list per "
            f"client: got {got} lists for num_clients={cfg.num_clients}"
        )
    owner: dict[int, int] = {}
    for c, tasks in enumerate(cfg.clients):
        for t in tasks:
            if not 0 <= t < num_tasks:
                raise ValueError(
                    f"partitioning.clients[{c}] lists task {t}; valid task "
                    f"indices are 0..{num_tasks - 1} (num_tasks={num_tasks})"
                )
            if t in owner:
                where = "twice" if owner[t] == c else f"and partitioning.clients[{owner[t]}]"
                raise ValueError(
                    f"task {t} is listed by partitioning.clients[{c}] {where}; "
                    "each task belongs to at most one client"
                )
            owner[t] = c
    return [sorted(tasks) for tasks in cfg.clients]


def _iid(by_task: list[list[int]], k: int, seed: int) -> list[list[int]]:
    pool = sorted(e for eps in by_task for e in eps)
    order = np.random.default_rng(seed).permutation(len(pool))
    shuffled = [pool[i] for i in order]
    return [shuffled[c::k] for c in range(k)]


def _dirichlet(by_task: list[list[int]], k: int, seed: int, alpha: float | None) -> list[list[int]]:
    if alpha is None:
        raise ValueError(
            "scheme dirichlet needs partitioning.alpha > 0 (e.g. 0.5; smaller is more skewed)"
        )
    rng = np.random.default_rng(seed)
    out: list[list[int]] = [[] for _ in range(k)]
    for eps in by_task:
        # Draw for every task, empty or not, so one task's size never shifts the others.
        p = rng.dirichlet(np.full(k, alpha))
        order = rng.permutation(len(eps))
        cuts = np.floor(np.cumsum(p)[:-1] * len(eps)).astype(np.int64)
        for c, part in enumerate(np.split(order, cuts)):
            out[c].extend(eps[i] for i in part)
    return out


# ---------------------------------------------------------------------------- assembly
def _val_split(episodes: list[int], fraction: float, seed: int, k: int) -> list[int]:
    n = len(episodes)
    if fraction <= 0 or n < 2:
        return []
    # Round half up, at least one held out, at least one left to train on.
    n_val = min(max(1, math.floor(fraction * n + 0.5)), n - 1)
    # Its own stream per (seed, client): the hold-out does not depend on other clients.
    picks = np.random.default_rng([seed, k]).choice(n, size=n_val, replace=False)
    return sorted(episodes[i] for i in picks)


def _make_client(
    k: int,
    tasks: list[int],
    episodes: list[int],
    val: list[int],
    frames: dict[int, int],
    task_names: Sequence[str] | None,
) -> ClientPartition:
    val_set = set(val)
    fields: dict[str, Any] = dict(
        site_id=site_id(k),
        tasks=tuple(tasks),
        task_names=None if task_names is None else tuple(task_names[t] for t in tasks),
        episodes=tuple(episodes),
        val_episodes=tuple(val),
        num_frames=sum(frames[e] for e in episodes),
        num_train_frames=sum(frames[e] for e in episodes if e not in val_set),
    )
    unhashed = ClientPartition(**fields, sha256="")
    return ClientPartition(**fields, sha256=_sha256(unhashed.body()))


def _client_groups(
    by_task: list[list[int]], num_tasks: int, cfg: PartitionConfig
) -> tuple[list[list[int]], list[list[int]]]:
    """(tasks, episodes) per client for the configured scheme."""
    k = cfg.num_clients
    if cfg.scheme in ("task_round_robin", "explicit"):
        if cfg.scheme == "task_round_robin":
            tasks = _round_robin(num_tasks, k)
        else:
            tasks = _explicit(cfg, num_tasks)
        return tasks, [sorted(e for t in ts for e in by_task[t]) for ts in tasks]
    if cfg.scheme == "iid":
        groups = _iid(by_task, k, cfg.seed)
    elif cfg.scheme == "dirichlet":
        groups = _dirichlet(by_task, k, cfg.seed, cfg.alpha)
    else:
        raise ValueError(
            f"unknown partitioning scheme {cfg.scheme!r}; valid: "
            "task_round_robin, iid, dirichlet, explicit"
        )
    task_of = {e: t for t, eps in enumerate(by_task) for e in eps}
    return [sorted({task_of[e] for e in g}) for g in groups], [sorted(g) for g in groups]


def partition(
    episodes: list[EpisodeInfo],
    num_tasks: int,
    cfg: PartitionConfig,
    *,
    task_names: Sequence[str] | None = None,
) -> PartitionManifest:
    """Split the episode table across cfg.num_clients clients; see the module docstring."""
    if task_names is not None and len(task_names) != num_tasks:
        raise ValueError(
            f"task_names has {len(task_names)} names for num_tasks={num_tasks}; "
            "give one name per task index, or none"
        )
    if cfg.scheme == "site_owned":
        raise ValueError(
            "partitioning scheme site_owned splits nothing: every site brings its own "
            "dataset and declares it when it registers (common/shard.py)"
        )
    by_task = _episodes_by_task(episodes, num_tasks)
    tasks, groups = _client_groups(by_task, num_tasks, cfg)
    empty = [site_id(c) for c, g in enumerate(groups) if not g]
    if empty:
        hint = (
            "raise partitioning.alpha, lower num_clients or try another seed"
            if cfg.scheme == "dirichlet"
            else "lower num_clients or give them tasks that have episodes"
        )
        raise ValueError(
            f"partitioning scheme {cfg.scheme} left {', '.join(empty)} with no "
            f"episodes ({len(episodes)} episodes, {cfg.num_clients} clients); "
            f"every client needs at least one: {hint}"
        )
    frames = {ep.index: ep.num_frames for ep in episodes}
    clients = tuple(
        _make_client(
            c, tasks[c], g, _val_split(g, cfg.val_fraction, cfg.seed, c), frames, task_names
        )
        for c, g in enumerate(groups)
    )
    return PartitionManifest(
        scheme=cfg.scheme,
        seed=cfg.seed,
        alpha=cfg.alpha if cfg.scheme == "dirichlet" else None,
        val_fraction=cfg.val_fraction,
        num_tasks=num_tasks,
        dataset_episodes=len(episodes),
        dataset_frames=sum(frames.values()),
        clients=clients,
    )
