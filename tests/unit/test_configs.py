"""Every shipped config loads; the paper configs say what the paper ran; bad configs fail
with a message that names the field and the valid choices."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from dvla.common.config import (
    ConfigError,
    FedAdamConfig,
    FedProxConfig,
    LerobotBackendConfig,
    experiment_model,
    load_config,
    parse_config,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ALL_YAML = sorted(CONFIGS.rglob("*.yaml"))
PAPER = CONFIGS / "paper"

HUB = {
    "pi05": "lerobot/pi05_base",
    "groot": "nvidia/GR00T-N1.7-3B",
    "smolvla": "lerobot/smolvla_base",
}
# Rounds of the global-federation runs: the last evaluated round of each policy's curve in
# the paper's convergence figure (every 20 rounds); Tables III and IV use 100.
ROUNDS = {"pi05": 100, "groot": 140, "smolvla": 160}

# file stem -> (paper table, scope, outside_scope, strategy, num_clients, rounds)
EXPECTED: dict[str, tuple[str, str, str, str, int, int]] = {}
for _p, _r in ROUNDS.items():
    _main = "action_head" if _p == "groot" else "full"
    EXPECTED[f"{_p}_libero_centralized"] = ("Table I", _main, "frozen", "fedavg", 1, _r)
    EXPECTED[f"{_p}_libero_fedavg"] = ("Table I", _main, "frozen", "fedavg", 8, _r)
    EXPECTED[f"{_p}_libero_lora"] = ("Table II", "lora", "frozen", "fedavg", 8, _r)
    for _s in ("action_head", "backbone"):
        EXPECTED[f"{_p}_libero_personal_{_s}"] = ("Table III", _s, "personal", "fedavg", 8, 100)
EXPECTED["pi05_libero_fedadam"] = ("Table IV", "full", "frozen", "fedadam", 8, 100)
EXPECTED["pi05_libero_fedprox"] = ("Table IV", "full", "frozen", "fedprox", 8, 100)
# The paper's printed files, kept verbatim (tests/unit/test_config_aliases.py): file stem
# -> the experiment name the paper gives it.
FIGURES = {"fig3_smolvla_libero_fl": "smolvla_libero_fl"}
# The real-robot study (Fig. real, Sec. Q5): file stem -> (number of sites, the site ids of
# a federated file, the paper's score of that bar in %).
SO101 = {
    "pi05_so101_2site_fedavg": (2, ["site-a", "site-b"], 55.0),
    "pi05_so101_2site_centralized": (1, None, 70.8),
    "pi05_so101_3site_fedavg": (3, ["site-a", "site-b", "site-c"], 43.3),
    "pi05_so101_3site_centralized": (1, None, 67.8),
}
SO101_FEATURES = {
    "observation.state": [6],
    "action": [6],
    "observation.images.overhead": [480, 640, 3],
    "observation.images.wrist": [480, 640, 3],
}


def test_configs_exist() -> None:
    assert sorted(p.stem for p in PAPER.glob("*.yaml")) == sorted([*EXPECTED, *FIGURES, *SO101])
    assert (CONFIGS / "tests" / "numpy_2sites.yaml").is_file()


@pytest.mark.parametrize("path", ALL_YAML, ids=[str(p.relative_to(CONFIGS)) for p in ALL_YAML])
def test_every_config_loads(path: Path) -> None:
    cfg = load_config(path)
    if path.parent in (PAPER, CONFIGS / "tests"):
        # One name per experiment, file and run alike; a figure keeps the paper's name.
        assert cfg.name == FIGURES.get(path.stem, path.stem)


@pytest.mark.parametrize("stem", sorted(EXPECTED))
def test_paper_config_matches_the_paper(stem: str) -> None:
    path = PAPER / f"{stem}.yaml"
    table, scope, outside, strategy, clients, rounds = EXPECTED[stem]
    assert path.read_text().startswith(f"# Paper {table},")  # the header names its row
    cfg = load_config(path)
    b = cfg.backend
    assert isinstance(b, LerobotBackendConfig)
    assert b.pretrained == HUB[b.policy] and stem.startswith(b.policy)
    assert (b.scope, b.outside_scope, b.lr) == (scope, outside, None)
    if scope == "lora":
        assert b.lora is not None and (b.lora.r, b.lora.alpha) == (64, 128.0)
    part = cfg.data.partitioning
    assert cfg.data.repo_id == "HuggingFaceVLA/libero"
    assert (part.scheme, part.num_clients, part.seed) == ("task_round_robin", clients, 0)
    assert (cfg.fl.strategy.name, cfg.fl.rounds, cfg.fl.local_steps) == (strategy, rounds, 250)
    if isinstance(cfg.fl.strategy, FedAdamConfig):
        assert cfg.fl.strategy.lr == 1e-3
    if isinstance(cfg.fl.strategy, FedProxConfig):
        assert cfg.fl.strategy.mu == 0.01
    ev = cfg.eval
    assert ev.benchmark is not None and ev.benchmark.name == "libero"
    assert ev.benchmark.suites == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert (ev.n_episodes_per_task, ev.every_n_rounds) == (10, 20)
    assert ev.replan_steps == (16 if b.policy == "groot" else 10)
    assert ev.personalized == (table == "Table III")


@pytest.mark.parametrize("stem", sorted(SO101))
def test_so101_config_matches_the_paper(stem: str) -> None:
    """pi0.5 on SO-101 sites: FedAvg, 250 local steps, the sites' own datasets (federated)
    or their merge (centralized), the two cameras renamed to pi0.5's, no LIBERO eval."""
    clients, sites, score = SO101[stem]
    text = (PAPER / f"{stem}.yaml").read_text()
    assert text.startswith("# Paper Fig. real (Sec. Q5),") and f"{score} %" in text
    cfg = load_config(PAPER / f"{stem}.yaml")
    b = cfg.backend
    assert isinstance(b, LerobotBackendConfig)
    assert (b.policy, b.pretrained, b.scope, b.lr) == ("pi05", HUB["pi05"], "full", None)
    assert b.rename_map == {
        "observation.images.overhead": "observation.images.base_0_rgb",
        "observation.images.wrist": "observation.images.left_wrist_0_rgb",
    }
    assert (cfg.fl.strategy.name, cfg.fl.local_steps, cfg.num_clients) == ("fedavg", 250, clients)
    assert cfg.eval.benchmark is None  # real-world trials, not LIBERO
    # Centralized and federated take the same optimizer steps (the paper states none).
    fed = load_config(PAPER / f"{stem.rsplit('_', 1)[0]}_fedavg.yaml")
    assert cfg.fl.rounds == fed.fl.rounds
    if sites is None:
        assert cfg.data.partitioning.scheme == "task_round_robin" and cfg.data.repo_id
        return
    assert cfg.data.partitioning.scheme == "site_owned" and cfg.fl.sites == sites
    assert cfg.data.features == SO101_FEATURES
    assert sorted(cfg.data.site_sources or {}) == sites
    assert cfg.data.normalization == "pooled"


def test_numpy_test_config() -> None:
    cfg = load_config(CONFIGS / "tests" / "numpy_2sites.yaml")
    assert cfg.backend.name == "numpy"
    assert (cfg.num_clients, cfg.fl.rounds, cfg.fl.local_steps) == (2, 3, 2)
    assert (cfg.fl.execution, cfg.transfer.chunk_size_bytes) == ("local", 4096)


# ---------------------------------------------------------------------------- errors
def _base() -> dict[str, Any]:
    return yaml.safe_load((PAPER / "pi05_libero_fedavg.yaml").read_text())


def _load_error(tmp_path: Path, data: Any) -> str:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert message.startswith(str(path))  # every message names the file
    return message


def _set(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    *parents, leaf = dotted.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
    node[leaf] = value
    return data


@pytest.mark.parametrize(
    ("dotted", "value", "expected"),
    [
        ("fl.roundz", 3, ["fl.roundz: unknown key", "valid keys here:", "rounds", "local_steps"]),
        ("fl.rounds", "ten", ["fl.rounds: Input should be a valid integer", "(got 'ten')"]),
        ("fl.rounds", [1], ["fl.rounds: Input should be a valid integer (got a list)"]),
        (
            "fl.strategy",
            {"name": "fedfoo"},
            [
                "fl.strategy: unknown name 'fedfoo'",
                # Every installed strategy, by name (the Krum and SCAFFOLD example plugins
                # sit in between).
                "valid names: fedadagrad, fedadam, fedavg, fedavgm, fedprox, fedyogi, ",
                "median, ",
                "trimmed_mean",
            ],
        ),
        ("fl.strategy", {"mu": 0.1}, ["fl.strategy: no name given; valid names: fedadagrad"]),
        (
            "fl.strategy",
            {"name": "fedprox", "mu": -1},
            ["fl.strategy.mu: Input should be greater than 0 (got -1)"],
        ),
        (
            "backend.policy",
            "openvla",
            # Every installed lerobot policy, by name (the ACT example plugin comes first).
            ["backend.policy: Input should be '", "'groot', 'pi05' or 'smolvla' (got 'openvla')"],
        ),
        (
            "backend.scope",
            "head",
            [
                "backend.scope: Input should be 'full', 'action_head', 'backbone' or 'lora' "
                "(got 'head')"
            ],
        ),
        (
            "backend.name",
            "tensorflow",
            ["backend: unknown name 'tensorflow'; valid names: lerobot, numpy"],
        ),
        ("fl.min_sites", 9, ["fl.min_sites (9) exceeds data.partitioning.num_clients (8)"]),
        (
            "backend.lora",
            {"r": 8},
            [
                "backend: backend.lora is set but backend.scope is 'full'",
                "federated with scope: lora (or leave scope out: lora implies it)",
                "to federate scope 'full', drop lora",
            ],
        ),
        (
            "fl.runtime_mode",
            "simulation",
            [
                "fl.runtime_mode is 'simulation' with execution 'grpc'",
                "flower and nvflare take simulation (the default) or deployment",
                "grpc and local take none (leave it out)",
            ],
        ),
        (
            "fl.execution",
            "ray",
            ["fl.execution: Input should be 'flower', 'grpc', 'local' or 'nvflare' (got 'ray')"],
        ),
        ("backend.outside_scope", "personal", ["'personal' but backend.scope is 'full'"]),
        (
            "eval.benchmark.suites",
            ["libero_90"],
            ["eval.benchmark.suites[0]: Input should be 'libero_spatial'", "(got 'libero_90')"],
        ),
        (
            "data.partitioning.scheme",
            "dirichlet",
            ["data.partitioning: partitioning.alpha is required for scheme 'dirichlet'"],
        ),
        (
            "transfer.upload_window_bytes",
            1000,
            ["transfer.upload_window_bytes: Input should be greater than or equal to 65536"],
        ),
        (
            "transfer.download_window_bytes",
            1 << 30,
            ["transfer.download_window_bytes: Input should be less than or equal to 268435456"],
        ),
    ],
)
def test_schema_errors_name_the_field_and_the_choices(
    tmp_path: Path, dotted: str, value: Any, expected: list[str]
) -> None:
    message = _load_error(tmp_path, _set(_base(), dotted, value))
    for part in expected:
        assert part in message, f"{part!r} not in:\n{message}"
    assert ".lerobot." not in message and ".fedprox." not in message  # no union tags


def test_missing_required_key(tmp_path: Path) -> None:
    data = _base()
    del data["backend"]
    assert "backend: required key is missing" in _load_error(tmp_path, data)


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"cannot read experiment config .*nope.yaml: No such"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match=r"cannot read experiment config .*: Is a directory"):
        load_config(tmp_path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("- a\n- b\n", r"bad.yaml: an experiment config is a YAML mapping, got list"),
        ("just a string\n", r"bad.yaml: an experiment config is a YAML mapping, got str"),
        ("name: [unclosed\n", r"bad.yaml: not valid YAML"),
        ("a: 1\n  b: 2\n", r"bad.yaml: not valid YAML"),
    ],
)
def test_not_a_config_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_errors_are_all_listed(tmp_path: Path) -> None:
    data = _set(_set(_base(), "fl.rounds", 0), "eval.image_size", 8)
    message = _load_error(tmp_path, data)
    assert "(2 error(s))" in message
    assert "fl.rounds: Input should be greater than or equal to 1 (got 0)" in message
    assert "eval.image_size: Input should be greater than or equal to 16 (got 8)" in message


def test_loaded_paper_config_round_trips() -> None:
    cfg = load_config(PAPER / "groot_libero_personal_backbone.yaml")
    again = experiment_model().model_validate(cfg.model_dump(mode="json"))
    assert again.config_hash() == cfg.config_hash()


def test_paper_reference_row_is_an_evaluation_only_experiment() -> None:
    """Table I's pi0.5 centralized row: the released LIBERO checkpoint at 50 episodes
    per task, scored as it is (configs/paper/reference/)."""
    from dvla.experiment.evalonly import describe

    cfg = load_config(PAPER / "reference" / "pi05_libero_released.yaml")
    b, ev = cfg.backend, cfg.eval
    assert isinstance(b, LerobotBackendConfig) and b.pretrained == "lerobot/pi05_libero"
    assert ev.only and ev.n_episodes_per_task == 50 and ev.benchmark is not None
    assert ev.benchmark.suites == ["libero_spatial", "libero_object", "libero_goal", "libero_10"]
    assert "lerobot/pi05_libero scored as it is" in describe(cfg)
    assert "50 episodes per task" in describe(cfg)


def test_the_upload_window_reaches_the_servers_http2_options() -> None:
    from dvla.common.wire import SERVER_OPTIONS, UPLOAD_WINDOW_BYTES, server_options

    assert ("grpc.http2.lookahead_bytes", UPLOAD_WINDOW_BYTES) in SERVER_OPTIONS
    opts = dict(server_options(16 << 20))
    assert opts["grpc.http2.lookahead_bytes"] == 16 << 20
    assert opts["grpc.http2.bdp_probe"] == 0  # fixed, not grown by the probe


def test_the_download_window_reaches_the_sites_http2_options() -> None:
    from dvla.common.wire import CLIENT_CHANNEL_OPTIONS, client_channel_options

    probed = dict(CLIENT_CHANNEL_OPTIONS)  # unset: gRPC's bandwidth-delay probe
    assert "grpc.http2.lookahead_bytes" not in probed and "grpc.http2.bdp_probe" not in probed
    opts = dict(client_channel_options(16 << 20))
    assert opts["grpc.http2.lookahead_bytes"] == 16 << 20
    assert opts["grpc.http2.bdp_probe"] == 0
    assert {k: v for k, v in opts.items() if "lookahead" not in k and "bdp" not in k} == probed


def test_the_windows_stay_out_of_the_dump_at_their_defaults() -> None:
    # The hash of an experiment that sets neither stays what it was, and a site of the
    # previous version (strict about keys) still takes the server's config.
    base = {
        "name": "w",
        "backend": {"name": "numpy", "shapes": [[4]]},
        "data": {"partitioning": {"num_clients": 1}},
    }
    plain = json.loads(parse_config(base).canonical_json())["transfer"]
    assert "upload_window_bytes" not in plain and "download_window_bytes" not in plain
    # Unset, the windows are sized (common/link_sizing.py): a set one, even the old
    # fixed 4 MiB, is the experiment's and in its dump.
    fixed = parse_config({**base, "transfer": {"upload_window_bytes": 4 << 20}})
    assert json.loads(fixed.canonical_json())["transfer"]["upload_window_bytes"] == 4 << 20
    sized = parse_config(
        {**base, "transfer": {"upload_window_bytes": 16 << 20, "download_window_bytes": 16 << 20}}
    )
    dumped = json.loads(sized.canonical_json())["transfer"]
    assert dumped["upload_window_bytes"] == dumped["download_window_bytes"] == 16 << 20
    assert parse_config(json.loads(sized.canonical_json())) == sized  # a site reads it back
