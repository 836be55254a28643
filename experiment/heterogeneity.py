"""How far apart the sites' data lie, from their statistics only (``decent-vla
heterogeneity RUN``): the paper's calibration measure (Sec. V, Q5, Fig. "calib").

Each site sent, at registration, the summaries of its features (common/featstats.py:
exact moments and a KLL sketch per dimension; no frame), and the server keeps those bytes
in ``STATE/stats/sites/<site-id>.stats``. From them alone this computes, for every vector
feature all sites sketched (``action`` first, then ``observation.state``): the W1 distance
per dimension between each pair of sites, with its error bound, in the dataset's units;
the pairs x dimensions that diverge most (the paper's "the wrist_roll distributions of
Sites A and B sit 101.8 degrees apart"); and, per feature, a figure of each site's
distribution per joint. Written to RUN/report/: heterogeneity.md, heterogeneity.json,
heterogeneity_<feature>.png.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from dvla.common import featstats
from dvla.common.state_layout import StateLayout

log = structlog.get_logger("dvla.experiment")

SITES_SUBDIR = "sites"  # under StateLayout.stats, as the server writes it
STATS_SUFFIX = ".stats"
FIRST_FEATURES = ("action", "observation.state")  # the order the paper reads them in
BINS = 40  # per joint and site in the figure: a shape, not a measure (W1 is the measure)
SITE_COLOURS = ("#1F6FA8", "#B4653A", "#3A8A4F", "#7B4FA8", "#A83A5C", "#8A7A2E")


class HeterogeneityError(ValueError):
    """No usable statistics; the message says what was found and what is expected."""


@dataclass(frozen=True)
class PairDistance:
    a: str  # site ids, a < b
    b: str
    w1: list[float]  # per dimension, the feature's units
    bound: list[float]  # featstats.wasserstein_error_bound, same units


@dataclass(frozen=True)
class FeatureHeterogeneity:
    feature: str
    dims: list[str]  # the dimensions' names (joint names when the dataset gives them)
    counts: dict[str, int]  # site -> frames
    means: dict[str, list[float]]  # site -> per-dimension mean (exact)
    pooled_std: list[float]  # of all sites' frames together (exact)
    pairs: list[PairDistance]


@dataclass(frozen=True)
class Divergence:
    feature: str
    dim: str
    a: str
    b: str
    w1: float
    bound: float
    mean_a: float
    mean_b: float


@dataclass(frozen=True)
class HeterogeneityReport:
    sites: list[str]
    features: list[FeatureHeterogeneity]
    top: list[Divergence]
    files: list[Path]


def sites_dir(path: Path) -> Path:
    """Where the sites' statistics are: RUN/server/stats/sites, or STATE/stats/sites."""
    for state in (path / "server", path):
        candidate = StateLayout(state).stats / SITES_SUBDIR
        if candidate.is_dir():
            return candidate
    raise HeterogeneityError(
        f"no site statistics under {path}: expected a run directory (RUN/server/stats/"
        f"{SITES_SUBDIR}/<site-id>{STATS_SUFFIX}) or a server state directory "
        f"(STATE/stats/{SITES_SUBDIR}/); each site's registration writes its file there"
    )


def load_sites(directory: Path) -> dict[str, featstats.SiteStats]:
    """Every site's decoded statistics, by site id; two sites at least."""
    files = sorted(directory.glob(f"*{STATS_SUFFIX}"))
    if not files:
        raise HeterogeneityError(
            f"{directory} holds no <site-id>{STATS_SUFFIX} file: no site sent statistics "
            "(sites send them when they register with data.partitioning.scheme site_owned)"
        )
    if len(files) < 2:
        raise HeterogeneityError(
            f"only {files[0].stem} sent statistics ({files[0]}); heterogeneity compares "
            "two sites or more"
        )
    out: dict[str, featstats.SiteStats] = {}
    for f in files:
        try:
            out[f.stem] = featstats.decode(f.read_bytes())
        except featstats.FeatureStatsError as err:
            raise HeterogeneityError(
                f"{f}: {err}; expected the bytes the site sent at registration "
                "(common/featstats.py encode)"
            ) from None
    return out


def _compared_features(sites: dict[str, featstats.SiteStats]) -> list[str]:
    """The vector features every site sketched, in the paper's order; shapes must agree."""
    ids = list(sites)
    shared = [k for k in sites[ids[0]] if all(k in sites[s] for s in ids[1:])]
    keys = [k for k in shared if all(sites[s][k].sketches is not None for s in ids)]
    for k in keys:
        shapes = {s: list(sites[s][k].mean.shape) for s in ids}
        if len({str(v) for v in shapes.values()}) > 1:
            listed = ", ".join(f"{s} {v}" for s, v in shapes.items())
            raise HeterogeneityError(
                f"feature {k!r} has different shapes across sites ({listed}); "
                "the sites must record the same robot's joints"
            )
    if not keys:
        raise HeterogeneityError(
            f"the sites {ids} share no sketched vector feature (action, observation.state); "
            "only those are compared"
        )
    first = [k for k in FIRST_FEATURES if k in keys]
    return first + sorted(k for k in keys if k not in first)


def _feature(key: str, sites: dict[str, featstats.SiteStats]) -> FeatureHeterogeneity:
    per = {s: stats[key] for s, stats in sites.items()}
    pooled = featstats.merge([{key: v} for v in per.values()])[key]
    pairs = []
    for a, b in itertools.combinations(sorted(per), 2):
        pairs.append(
            PairDistance(
                a=a,
                b=b,
                w1=featstats.wasserstein(per[a], per[b]).tolist(),
                bound=featstats.wasserstein_error_bound(per[a], per[b]).tolist(),
            )
        )
    return FeatureHeterogeneity(
        feature=key,
        dims=next(iter(per.values())).dim_names(),
        counts={s: v.count for s, v in per.items()},
        means={s: v.mean.reshape(-1).tolist() for s, v in per.items()},
        pooled_std=pooled.std.reshape(-1).tolist(),
        pairs=pairs,
    )


def _top(features: list[FeatureHeterogeneity], n: int) -> list[Divergence]:
    rows = [
        Divergence(
            feature=f.feature,
            dim=f.dims[d],
            a=p.a,
            b=p.b,
            w1=p.w1[d],
            bound=p.bound[d],
            mean_a=f.means[p.a][d],
            mean_b=f.means[p.b][d],
        )
        for f in features
        for p in f.pairs
        for d in range(len(f.dims))
    ]
    return sorted(rows, key=lambda r: -r.w1)[:n]


def _num(x: float) -> str:
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:#.3g}"


def top_table(top: list[Divergence]) -> str:
    from dvla.experiment.report import markdown_table

    headers = ["feature", "dim", "sites", "W1", "± bound", "mean (first)", "mean (second)"]
    rows = [
        [r.feature, r.dim, f"{r.a} / {r.b}", _num(r.w1), _num(r.bound), _num(r.mean_a),
         _num(r.mean_b)]
        for r in top
    ]  # fmt: skip
    return markdown_table(headers, rows)


def _feature_table(f: FeatureHeterogeneity) -> str:
    from dvla.experiment.report import markdown_table

    headers = ["dim", *(f"W1 {p.a} / {p.b}" for p in f.pairs), "pooled std"]
    rows = [
        [name, *(f"{_num(p.w1[d])} ± {_num(p.bound[d])}" for p in f.pairs), _num(f.pooled_std[d])]
        for d, name in enumerate(f.dims)
    ]
    return markdown_table(headers, rows)


def _markdown(rep: HeterogeneityReport, src: Path) -> str:
    eps = featstats.quantile_rank_error()
    lines = [
        "# Cross-site heterogeneity",
        "",
        f"From the sites' feature statistics only ({src}): {len(rep.sites)} sites, "
        + ", ".join(f"{s} ({rep.features[0].counts[s]:,} frames)" for s in rep.sites)
        + ".",
        "",
        "W1 is the Wasserstein-1 distance per dimension between two sites' distributions, "
        "in the dataset's units, computed from their KLL sketches (k="
        f"{featstats.SKETCH_K}, rank error {eps:.4f}); ± is its bound: the rank error "
        f"times each site's range plus the {featstats.W1_GRID}-rank grid's (99 % conf.).",
        "",
        "## Most divergent",
        "",
        top_table(rep.top),
    ]
    for f in rep.features:
        lines += ["", f"## {f.feature}", "", _feature_table(f)]
    return "\n".join(lines) + "\n"


def png_name(feature: str) -> str:
    return f"heterogeneity_{feature.replace('.', '_')}.png"


def plot_feature(
    het: FeatureHeterogeneity, sites: dict[str, featstats.SiteStats], path: Path
) -> None:
    """One panel per dimension, each site's density from its sketch (PMF over shared
    bins) in its own colour, titled with its widest pair: the shape of the paper's
    per-joint calibration figure."""
    from dvla.experiment.report import _figure

    key = het.feature
    per = {s: sites[s][key] for s in sorted(sites)}
    names = het.dims
    cols = min(len(names), 3)
    rows = -(-len(names) // cols)
    fig = _figure(3.4 * cols, 2.5 * rows + 0.4)
    axes = fig.subplots(rows, cols, squeeze=False).reshape(-1)
    for d, name in enumerate(names):
        lo = min(float(v.min.reshape(-1)[d]) for v in per.values())
        hi = max(float(v.max.reshape(-1)[d]) for v in per.values())
        edges = np.linspace(lo, hi if hi > lo else lo + 1.0, BINS + 1)
        ax = axes[d]
        for i, (site, v) in enumerate(per.items()):
            sketch = (v.sketches or [])[d]
            # get_pmf's m split points give m + 1 masses: below edges[1] .. above edges[-2].
            mass = np.array(sketch.get_pmf(list(edges[1:-1])))
            density = mass / np.diff(edges)
            colour = SITE_COLOURS[i % len(SITE_COLOURS)]
            ax.stairs(density, edges, fill=True, alpha=0.3, color=colour)
            ax.stairs(density, edges, color=colour, label=site)
        widest = max(het.pairs, key=lambda p: p.w1[d])
        ax.set_title(f"{name}  (W1 {widest.a}/{widest.b} {_num(widest.w1[d])})", fontsize="medium")
        ax.set_yticks([])
        ax.grid(alpha=0.3)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    axes[0].legend(fontsize="small", loc="best")
    fig.suptitle(f"{key}: per-site distributions (from the sites' sketches)")
    fig.savefig(path, dpi=120)


def build_heterogeneity(path: Path, out: Path | None = None, top: int = 10) -> HeterogeneityReport:
    """Read RUN's (or STATE's) site statistics, write the report files into ``out``
    (default PATH/report), and return what they say."""
    src = sites_dir(path)
    sites = load_sites(src)
    keys = _compared_features(sites)
    features = [_feature(k, sites) for k in keys]
    target = out if out is not None else path / "report"
    target.mkdir(parents=True, exist_ok=True)
    rep = HeterogeneityReport(
        sites=sorted(sites), features=features, top=_top(features, top), files=[]
    )
    md, js = target / "heterogeneity.md", target / "heterogeneity.json"
    md.write_text(_markdown(rep, src))
    js.write_text(json.dumps(_json(rep), indent=1) + "\n")
    files = [md, js]
    for f in features:
        files.append(target / png_name(f.feature))
        plot_feature(f, sites, files[-1])
    rep.files.extend(files)
    head = rep.top[0]
    log.info(
        "heterogeneity.done",
        sites=rep.sites,
        features=keys,
        out=str(target),
        top=f"{head.feature}/{head.dim} {head.a}-{head.b} W1={head.w1:.3g}",
    )
    return rep


def _json(rep: HeterogeneityReport) -> dict[str, Any]:
    return {
        "sites": rep.sites,
        "sketch_k": featstats.SKETCH_K,
        "quantile_rank_error": featstats.quantile_rank_error(),
        "w1_grid": featstats.W1_GRID,
        "features": {f.feature: asdict(f) for f in rep.features},
        "top": [asdict(r) for r in rep.top],
    }


def heterogeneity_command(path: str, out: str | None, top: int) -> int:
    """``decent-vla heterogeneity RUN [--out DIR] [--top N]``: the table and the paths;
    a HeterogeneityError (the cli's exit 2) when the statistics are missing or unusable."""
    if top < 1:
        raise HeterogeneityError(f"--top {top}: give 1 or more rows")
    root = Path(path)
    if not root.is_dir():
        raise HeterogeneityError(f"{root} is not a directory (a run or a server state dir)")
    rep = build_heterogeneity(root, Path(out) if out else None, top)
    print(top_table(rep.top))
    for f in rep.files:
        print(f"wrote {f}")
    return 0
