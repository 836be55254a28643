"""The plan of an experiment: its partition and its payload, before anything runs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from dvla.common import plugins
from dvla.common.config import ExperimentConfig, LerobotBackendConfig, NumpyBackendConfig
from dvla.common.partition import PartitionManifest, experiment_sites, partition
from dvla.common.tensors import Manifest
from dvla.experiment.codec_bytes import DirectionBytes, compression_note, direction_bytes


@dataclass
class Plan:
    exp: ExperimentConfig
    partition: PartitionManifest | None  # None for the numpy backend (no dataset)
    # None when not measured (a real run skips it: the sites measure it for real)
    scope_params: int | None
    personal_params: int | None
    payload_bytes: int | None  # bf16 bytes per direction per site per round
    payload_note: str = ""
    recipe: str = ""  # the resolved training recipe, one knob per line (lerobot backend)

    @property
    def site_ids(self) -> list[str]:
        return experiment_sites(self.exp)

    @property
    def directions(self) -> tuple[DirectionBytes, DirectionBytes] | None:
        """(upload, download) per site per round under the experiment's codecs."""
        if self.scope_params is None:
            return None
        return direction_bytes(self.exp, self.scope_params)

    @property
    def total_bytes(self) -> int | None:
        """Both directions under their codecs, every site, every round (before
        compression)."""
        if self.directions is None:
            return None
        up, down = self.directions
        return (up.nbytes + down.nbytes) * self.exp.num_clients * self.exp.fl.rounds


def make_partition(exp: ExperimentConfig) -> PartitionManifest | None:
    """The split of data.repo_id; None without one (no dataset, or scheme site_owned)."""
    if exp.data.repo_id is None or exp.data.partitioning.scheme == "site_owned":
        return None
    from dvla.client.dataset import episode_table

    tasks, episodes = episode_table(exp.data.repo_id, exp.data.root)
    return partition(episodes, len(tasks), exp.data.partitioning, task_names=tasks)


def payload(exp: ExperimentConfig) -> tuple[int, int, int, str]:
    """(scope params, personal params, bf16 bytes per direction, note).

    A local pretrained directory is measured as it is (the policy the sites will load);
    a hub id is measured on the full-size reference architecture built on the meta
    device, which needs no weights and no network.
    """
    if isinstance(exp.backend, NumpyBackendConfig):
        from dvla.common.numpy_scope import scope_manifest

        n = _with_strategy_tensors(exp, scope_manifest(exp.backend))
        return n, 0, 2 * n, ""
    from dvla.common.logs import prints_to_log

    # lerobot print()s while it builds ("Reducing the number of VLM layers to 16 ..."):
    # the tool's log file takes it, the terminal shows the plan.
    with prints_to_log("lerobot"):
        return _lerobot_payload(exp)


def _lerobot_payload(exp: ExperimentConfig) -> tuple[int, int, int, str]:
    assert isinstance(exp.backend, LerobotBackendConfig)
    from pathlib import Path

    if Path(exp.backend.pretrained).is_dir():
        from dvla.client.backends.lerobot_backend import build_site_policy
        from dvla.client.dataset import readable_metadata

        meta = readable_metadata(exp.data.any_source, exp.data.root)  # features, as a site has
        *_, layout = build_site_policy(exp.backend, "cpu", meta)
        scope = _with_strategy_tensors(exp, layout.manifest)
        personal = sum(int(p.numel()) for p in layout.personal.values())
        return scope, personal, 2 * scope, f"measured on {exp.backend.pretrained}"
    from dvla.experiment.payload import payload_report

    rep: dict[str, Any] = payload_report(exp)
    extra = plugins.strategy(exp.fl.strategy.name).scope is not None
    return (
        int(rep["scope_params"]),
        int(rep["personal_params"]),
        int(rep["bytes_per_direction"]),
        "full-size reference architecture (meta device). "
        + str(rep.get("note", ""))
        + (f" The {exp.fl.strategy.name} strategy's own tensors are not counted." if extra else ""),
    )


def _with_strategy_tensors(exp: ExperimentConfig, policy_scope: Manifest) -> int:
    """Parameters on the wire: the policy's scope and the tensors the strategy adds to it
    (SCAFFOLD's control variates double it)."""
    extend = plugins.strategy(exp.fl.strategy.name).scope
    return (extend(policy_scope) if extend is not None else policy_scope).numel


def make_plan(
    exp: ExperimentConfig,
    partition_manifest: PartitionManifest | None = None,
    *,
    dataset_optional: bool = False,
    with_payload: bool = True,
) -> Plan:
    """The plan; with dataset_optional, a dataset that cannot be read (offline, not yet
    downloaded) leaves the partition out instead of failing (for --dry-run)."""
    note = ""
    part = partition_manifest
    if part is None:
        try:
            part = make_partition(exp)
        except Exception as err:  # lerobot raises several kinds for an unreachable dataset
            if not dataset_optional:
                raise
            note = f"partition not shown: dataset {exp.data.repo_id} unreadable here ({err})"
    recipe = plan_recipe_text(exp)
    if not with_payload:
        return Plan(exp, part, None, None, None, note, recipe)
    scope, personal, nbytes, pnote = payload(exp)
    joined = "; ".join(x for x in (pnote, note) if x)
    return Plan(exp, part, scope, personal, nbytes, joined, recipe)


def plan_recipe_text(exp: ExperimentConfig) -> str:
    """The sites' recipe (preset + YAML overrides, with each value's origin)."""
    if not isinstance(exp.backend, LerobotBackendConfig):
        return ""
    from dvla.client.backends.lerobot_recipe import plan_recipe, steps_note

    total = exp.fl.rounds * exp.fl.local_steps
    recipe, note = plan_recipe(exp.backend, total)
    extra = steps_note(total, recipe)
    return "\n".join(x for x in (f"  ({note})", recipe.describe(), extra and f"  ({extra})") if x)


def human_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1000
    return f"{n:.2f} TB"


def direction_lines(directions: tuple[DirectionBytes, ...]) -> list[str]:
    """One line per direction: its codec and exact bytes per site per round."""
    return [
        f"{d.direction:<12} {d.codec}: {d.arithmetic} = {d.nbytes:,} B "
        f"({human_bytes(d.nbytes)}) per site per round"
        for d in directions
    ]


def format_plan(plan: Plan) -> str:
    exp = plan.exp
    b = exp.backend
    policy = (
        f"{b.name}/{b.policy} ({b.pretrained}, scope {b.scope})"
        if isinstance(b, LerobotBackendConfig)
        else "numpy test backend"
    )
    mode = f" ({exp.fl.runtime_mode})" if exp.fl.runtime_mode else ""
    lines = [
        f"experiment   {exp.name}  (config sha256 {exp.config_hash()[:16]})",
        f"policy       {policy}",
        f"execution    {exp.fl.execution}{mode}: {exp.num_clients} site(s), {exp.fl.rounds} rounds "
        f"x {exp.fl.local_steps} local steps, strategy {exp.fl.strategy.name}",
    ]
    if isinstance(b, LerobotBackendConfig):  # what the checkpoint's inputs are fed from
        renames = ", ".join(f"{k} -> {v}" for k, v in b.rename_map.items()) or "none"
        lines.append(f"inputs       rename_map: {renames}; empty_cameras: {b.empty_cameras}")
    if plan.payload_bytes is None or plan.total_bytes is None:
        lines.append(
            "payload      measured by the sites; shown per round below "
            "(`--dry-run` or `decent-vla payload` estimate it)"
        )
    else:
        lines += [
            f"scope        {plan.scope_params:,} parameters federated, "
            f"{plan.personal_params:,} personal",
            f"payload      {human_bytes(plan.payload_bytes)} bf16 per direction per site per round",
            *direction_lines(plan.directions or ()),
            f"total        {human_bytes(plan.total_bytes)} over the run (both directions, "
            "before compression)",
            f"             {compression_note(exp)}",
        ]
    if exp.privacy.gaussian:
        lines.append(f"privacy      {privacy_text(exp)}")
    if exp.privacy.secagg:
        lines.append(f"secure agg   {secagg_text(exp)}")
    if plan.payload_note:
        lines.append(f"note         {plan.payload_note}")
    if plan.recipe:
        lines.append(f"recipe       {'knob':<15} {'value':<40} origin")
        lines.append(plan.recipe)
    if exp.data.partitioning.scheme == "site_owned":
        feats = ", ".join(f"{k} {v}" for k, v in (exp.data.features or {}).items())
        lines.append(
            f"partition    site_owned: every site brings its own dataset; features checked: {feats}"
        )
    if isinstance(b, LerobotBackendConfig):
        lines.append(f"normalizer   {normalizer_text(exp)}")
    if exp.data.site_sources:
        for sid, src in exp.data.site_sources.items():
            lines.append(f"  {sid:<10} trains on {src}")
    if plan.partition is not None:
        p = plan.partition
        lines.append(
            f"partition    {exp.data.partitioning.scheme}, seed "
            f"{exp.data.partitioning.seed}, sha256 {p.sha256[:16]}"
        )
        lines.append(f"  {'site':<10} {'tasks':<24} {'episodes':>8} {'val':>5} {'frames':>9}")
        for c in p.clients:
            tasks = ",".join(map(str, c.tasks))
            lines.append(
                f"  {c.site_id:<10} {tasks[:24]:<24} {c.num_episodes:>8} "
                f"{len(c.val_episodes):>5} {c.num_frames:>9}"
            )
    return "\n".join(lines)


def privacy_text(exp: ExperimentConfig) -> str:
    """The epsilon the planned rounds cost (common/accounting.py) and the round that
    would pass privacy.target_epsilon (the run stops before it)."""
    from dvla.common.accounting import planned_epsilon
    from dvla.common.config import fraction_of

    p, n = exp.privacy, exp.num_clients
    # server/sampling.draw_size, over the whole partition's pool.
    drawn = min(n, max(exp.min_sites, fraction_of(exp.fl.fraction_fit, n)))
    rate = 1.0 if p.local else drawn / n
    eps = planned_epsilon(p, [rate] * exp.fl.rounds)
    who = "each site's own, sigma/2 a round" if p.local else f"sampling rate {rate:.4g}"
    text = (
        f"gaussian {p.mode}, clip {p.clip_norm:g}, sigma {p.noise_multiplier:g}, "
        f"{p.accountant}: epsilon {eps[-1]:.4g} at delta {p.target_delta:g} after "
        f"{exp.fl.rounds} rounds ({who})"
    )
    if p.target_epsilon is not None:
        past = next((i + 1 for i, e in enumerate(eps) if e > p.target_epsilon), None)
        stop = "never passed" if past is None else f"round {past} would pass it"
        stop += "" if past is None else f", the run stops after round {past - 1}"
        text += f"; target_epsilon {p.target_epsilon:g}: {stop}"
    return text


def secagg_text(exp: ExperimentConfig) -> str:
    """Secure aggregation's threshold and the fixed point's step for a full draw."""
    from dvla.common.config import fraction_of
    from dvla.common.secagg import FixedPoint
    from dvla.common.secagg_round import default_threshold

    s = exp.privacy.secure_aggregation
    assert s is not None
    n = exp.num_clients
    drawn = min(n, max(exp.min_sites, fraction_of(exp.fl.fraction_fit, n)))
    t = s.threshold if s.threshold is not None else default_threshold(drawn)
    fp = FixedPoint.choose(s.max_abs, drawn)
    noise = f"; DP noise {s.noise}" if exp.privacy.central else ""
    return (
        f"{drawn} sites a round, unmasked from {t} of their answers ({drawn - t} may drop "
        f"out after uploading); Z_2^32, |delta| <= {s.max_abs:g} a site, step "
        f"{fp.step:.3g} (the sum within {drawn * fp.step / 2:.3g}){noise}"
    )


def normalizer_text(exp: ExperimentConfig) -> str:
    """What the sites normalize with, and what the export will carry (never, silently,
    the checkpoint's statistics: client/export.py normalizer_source)."""
    from dvla.common.featstats import quantile_rank_error

    site_owned = exp.data.partitioning.scheme == "site_owned"
    rank = f"quantiles within {quantile_rank_error():.2%} in rank"
    if exp.data.normalization == "per_site":
        return (
            "per_site: each site its own shard's statistics, kept with it; each site's "
            f"export carries its own, the global's the sites' merged ({rank})"
        )
    if site_owned:
        return (
            "pooled: the server merges the statistics each site sends (exact mean, std, "
            f"min, max; {rank}) when round 1 opens; every site trains with it and the "
            "export carries it (RUN/server/stats/pooled.json)"
        )
    return (
        f"pooled: the dataset's own statistics ({exp.data.repo_id}), which every site reads; "
        "an export where the dataset is unreadable carries the sites' merged statistics"
    )
