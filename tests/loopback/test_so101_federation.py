"""Two synthetic SO-101 sites that own their data, federated by real daemons (`decent-vla
run`): each sends only its statistics, the server pools them into the one normalizer both
train with and the export carries, and the heterogeneity report recovers the sites'
calibration offset from the statistics alone (issue 27)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dvla.common import featstats, normalizer
from tests.procs import run_config

pytestmark = [pytest.mark.loopback, pytest.mark.lerobot]
SITES = ("site-a", "site-b")


def _column(path: Path, key: str) -> np.ndarray:
    import pyarrow.parquet as pq

    tables = [pq.read_table(p, columns=[key]) for p in sorted(path.glob("data/**/*.parquet"))]
    return np.concatenate([np.stack(t.column(key).to_pylist()) for t in tables])


def test_two_site_owned_arms_pool_their_statistics_and_show_their_offset(
    tmp_path: Path, so101_two_sites: dict[str, Path]
) -> None:
    from scipy.stats import wasserstein_distance

    from dvla.experiment.heterogeneity import build_heterogeneity

    data, policy = so101_two_sites, so101_two_sites["policy"]
    cfg = {
        "name": "so101-two-sites",
        "backend": {
            "name": "lerobot",
            "policy": "pi05",
            "pretrained": str(policy),
            "device": "cpu",
            "batch_size": 2,
        },
        "data": {
            "site_sources": {s: str(data[s]) for s in SITES},
            "features": {"observation.state": [6], "action": [6]},
            "partitioning": {"scheme": "site_owned", "num_clients": 2},
        },
        "fl": {"sites": list(SITES), "rounds": 1, "local_steps": 2},
        "server": {"done_grace_s": 10},
    }
    out = run_config(cfg, tmp_path)
    (row,) = [json.loads(x) for x in (out / "server" / "rounds.jsonl").read_text().splitlines()]
    assert row["num_sites"] == 2 and np.isfinite(row["train_loss"])

    # The pool: exact moments of both sites' frames, which never left them.
    stats = out / "server" / "stats"
    assert sorted(p.name for p in (stats / "sites").iterdir()) == ["site-a.stats", "site-b.stats"]
    raw = (stats / "pooled.json").read_bytes()
    pooled = normalizer.decode(raw)
    both = np.concatenate([_column(data[s], "action") for s in SITES])
    np.testing.assert_allclose(pooled["action"]["mean"], both.mean(0), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(pooled["action"]["std"], both.std(0), rtol=1e-5, atol=1e-4)
    # Each site swapped it in before training round 1.
    for sid in SITES:
        events = [json.loads(x) for x in (out / "logs" / f"{sid}.log").read_text().splitlines()]
        swapped = [e for e in events if e.get("event") == "site.normalizer"]
        assert [e["sha256"] for e in swapped] == [normalizer.digest(raw)[:16]]
    # The export carries it: the sites' 6-d action space and statistics.
    final = out / "final_policy"
    assert json.loads((final / "config.json").read_text())["output_features"]["action"][
        "shape"
    ] == [6]
    assert "pooled at the server" in (final / "README.md").read_text()

    # Heterogeneity from the statistics alone: wrist_roll's W1 between the sites is the
    # raw data's W1 (dominated by the 100-degree offset) within the sketches' bound.
    build_heterogeneity(out)  # `decent-vla heterogeneity RUN`, in this process
    doc = json.loads((out / "report" / "heterogeneity.json").read_text())
    (pair,) = doc["features"]["action"]["pairs"]
    dim = doc["features"]["action"]["dims"].index("wrist_roll.pos")
    a, b = (_column(data[s], "action")[:, 4] for s in SITES)
    exact = wasserstein_distance(a, b)
    assert exact > 90
    assert abs(pair["w1"][dim] - exact) <= pair["bound"][dim]
    assert doc["top"][0]["dim"] == "wrist_roll.pos"
    assert (out / "report" / "heterogeneity_action.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    sent = featstats.decode((stats / "sites" / "site-a.stats").read_bytes())
    assert sent["action"].count == len(a)
