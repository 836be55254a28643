"""A node without the hub: `decent-vla fetch` and one clear line for what is missing.

There is no hub here, so the hub cache is a stand-in laid out as huggingface_hub lays it
out (``models--org--name/refs/main`` naming ``snapshots/<rev>/``), and the hub endpoint
points at a closed port. What the paper's configs need is checked against what lerobot
0.6.1 loads for each policy (FACTS.md, "Tiny real policies").
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
LIBERO = ("dataset", "HuggingFaceVLA/libero", "dataset")
SMOLVLM = ("VLM config and processor", "HuggingFaceTB/SmolVLM2-500M-Video-Instruct", "model")
PALIGEMMA = ("tokenizer", "google/paligemma-3b-pt-224", "model")
COSMOS = ("VLM processor", "nvidia/Cosmos-Reason2-2B", "model")


def _ckpt(repo: str) -> tuple[str, str, str]:
    return ("policy checkpoint", repo, "model")


# The SO-101 studies: a centralized reference trains on the merged recordings (a
# placeholder id); a federated one names no dataset to fetch, each site holds its own.
SO101_DATASETS = {
    "pi05_so101_2site_centralized": "your-lab/so101_stack_2site_pooled",
    "pi05_so101_3site_centralized": "your-lab/so101_stack_3site_pooled",
    "pi05_so101_2site_fedavg": None,
    "pi05_so101_3site_fedavg": None,
}
EXPECTED = {
    "smolvla": [_ckpt("lerobot/smolvla_base"), SMOLVLM, LIBERO],
    "pi05": [_ckpt("lerobot/pi05_base"), PALIGEMMA, LIBERO],
    "groot": [_ckpt("nvidia/GR00T-N1.7-3B"), COSMOS, LIBERO],
}


@pytest.fixture
def hub(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """An empty hub cache and lerobot dataset cache, offline, the endpoint a closed port."""
    from huggingface_hub import constants
    from lerobot.utils import constants as lr

    from dvla.experiment import cli

    caches = {"models": tmp_path / "hub", "datasets": tmp_path / "lerobot-hub"}
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(caches["models"]))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setattr(lr, "HF_LEROBOT_HUB_CACHE", caches["datasets"])
    monkeypatch.setattr(cli, "configure_logging", lambda *a, **k: None)  # process-wide
    monkeypatch.chdir(tmp_path)
    return caches


def _rows(out: str) -> list[str]:
    """stdout without the log events (structlog prints them there unconfigured)."""
    return [r for r in out.splitlines() if " fetch." not in r]


def _cache(cache: Path, kind: str, repo: str, ref: str, files: dict[str, bytes]) -> Path:
    base = cache / f"{kind}s--{repo.replace('/', '--')}"
    (base / "refs").mkdir(parents=True)
    (base / "refs" / ref).write_text("0123abcd")
    snap = base / "snapshots" / "0123abcd"
    for name, data in files.items():
        (snap / name).parent.mkdir(parents=True, exist_ok=True)
        (snap / name).write_bytes(data)
    return snap


@pytest.mark.usefixtures("hub")
def test_what_each_paper_config_needs() -> None:
    from dvla.common.config import load_config
    from dvla.experiment.fetch import needs

    paths = sorted((REPO / "configs" / "paper").glob("*.yaml"))
    assert len(paths) >= 18
    for path in paths:
        exp = load_config(path)
        got = [(n.role, n.repo_id, n.repo_type) for n in needs(exp)]
        want = EXPECTED[exp.backend.policy]  # type: ignore[union-attr]
        if path.stem in SO101_DATASETS:  # the sites' own data: never fetched for them
            pooled = SO101_DATASETS[path.stem]
            want = want[:-1] + ([("dataset", pooled, "dataset")] if pooled else [])
        assert got == want, path.name
    released = load_config(REPO / "configs" / "paper" / "reference" / "pi05_libero_released.yaml")
    got = [(n.role, n.repo_id) for n in needs(released)]
    assert got == [("policy checkpoint", "lerobot/pi05_libero"), PALIGEMMA[:2]]  # no training
    smolvlm = next(n for n in needs(load_config(paths[-1])) if n.role.startswith("VLM"))
    assert smolvlm.allow_patterns is not None and "*.json" in smolvlm.allow_patterns


def test_fetch_finds_the_cached_repos_and_sizes_them(
    hub: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dvla.client.dataset import resolve_source
    from dvla.experiment import cli

    # The checkpoint's own config names its VLM: that one is needed, not lerobot's default.
    config = b'{"type": "smolvla", "vlm_model_name": "acme/tiny-vlm"}'
    _cache(hub["models"], "model", "lerobot/smolvla_base", "main",
           {"config.json": config, "model.safetensors": b"w" * 3000})  # fmt: skip
    _cache(hub["models"], "model", "acme/tiny-vlm", "main", {"tokenizer.json": b"t" * 500})
    files = {"meta/info.json": b"{}", "data/chunk-000/file-000.parquet": b"p" * 20_000}
    data = _cache(hub["datasets"], "dataset", "HuggingFaceVLA/libero", "v3.0", files)
    exp = tmp_path / "exp.yaml"
    exp.write_text((REPO / "configs" / "paper" / "smolvla_libero_fedavg.yaml").read_text())

    assert cli.main(["fetch", str(exp)]) == 0
    rows = _rows(capsys.readouterr().out)
    assert [r.split()[:5] for r in rows[:3]] == [
        ["policy", "checkpoint", "lerobot/smolvla_base", "model", "3.1"],  # 3,054 bytes
        ["VLM", "config", "and", "processor", "acme/tiny-vlm"],
        ["dataset", "HuggingFaceVLA/libero", "dataset", "20.0", "KB"],
    ]
    assert all("in the cache" in r for r in rows[:3]), rows
    assert rows[3].startswith("3 item(s) here, 23.6 KB in all"), rows
    # Offline, lerobot would ask the hub for the dataset's version tags; the snapshot is
    # handed over as the dataset's root instead.
    assert resolve_source("HuggingFaceVLA/libero", None) == ("HuggingFaceVLA/libero", str(data))

    assert cli.main(["fetch", "--dry-run", str(exp)]) == 0
    assert _rows(capsys.readouterr().out)[-1] == "3 of 3 here (23.6 KB); 0 to download"


def test_fetch_names_each_missing_repo_in_one_line(
    hub: dict[str, Path], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from huggingface_hub import constants

    from dvla.experiment import cli

    config = str(REPO / "configs" / "paper" / "pi05_libero_fedavg.yaml")
    assert cli.main(["fetch", config]) == 2
    err = capsys.readouterr().err.splitlines()
    assert [line.split("'")[1] for line in err] == [
        "lerobot/pi05_base", "google/paligemma-3b-pt-224", "HuggingFaceVLA/libero"
    ]  # fmt: skip
    assert all("HF_HUB_OFFLINE is set; unset HF_HUB_OFFLINE to download it" in e for e in err)
    assert str(hub["datasets"]) in err[2] and str(hub["models"]) in err[0]

    # Online with the hub unreachable (a closed port): the same items, "unreachable".
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    assert cli.main(["fetch", "--dry-run", config]) == 0  # lists without asking the hub
    assert _rows(capsys.readouterr().out)[-1] == "0 of 3 here (0 B); 3 to download"


def _experiment(tmp_path: Path, pretrained: str, data: str) -> Path:
    doc = yaml.safe_load((REPO / "configs" / "demo.yaml").read_text())
    doc["backend"]["pretrained"], doc["data"]["repo_id"] = pretrained, data
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.usefixtures("hub")
def test_a_missing_checkpoint_or_dataset_is_one_line_exit_2(
    tmp_path: Path, synthetic_dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dvla.experiment import cli

    cases = [
        # (pretrained, data, command, what the line names, why)
        ("lerobot/smolvla_base", str(synthetic_dataset), "pin",
         "the smolvla checkpoint 'lerobot/smolvla_base'", "not in the hub cache"),
        ("/nowhere/ckpt", str(synthetic_dataset), "pin",
         "the smolvla checkpoint '/nowhere/ckpt'", "no such local directory"),
        ("lerobot/smolvla_base", "/nowhere/libero", "partition",
         "the dataset '/nowhere/libero'", "no such local directory"),
        ("lerobot/smolvla_base", "HuggingFaceVLA/libero", "partition",
         "the dataset 'HuggingFaceVLA/libero'", "not in the hub cache"),
    ]  # fmt: skip
    for pretrained, data, command, what, why in cases:
        exp = _experiment(tmp_path, pretrained, data)
        args = [command, str(exp)] + ([str(tmp_path / "p.json")] if command == "partition" else [])
        assert cli.main(args) == 2, (pretrained, data)
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert err.startswith(f"decent-vla {command}: cannot load {what}: {why}"), err
        assert ("decent-vla fetch" in err) == (why == "not in the hub cache"), err

    # `decent-vla run` says so before it writes a run directory or starts a daemon.
    for pretrained, data, what, why in [
        ("lerobot/smolvla_base", str(synthetic_dataset), "the policy checkpoint", "not in the"),
        (str(synthetic_dataset), "/nowhere/libero", "the dataset", "no such local directory"),
    ]:
        exp = _experiment(tmp_path, pretrained, data)
        assert cli.main(["run", str(exp), "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"decent-vla run: cannot load {what} " in err, err
        assert why in err and not (tmp_path / "run").exists()


def test_each_hub_failure_has_its_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    import httpx
    from huggingface_hub import constants
    from huggingface_hub.errors import GatedRepoError, RepositoryNotFoundError

    from dvla.client.hub import HubUnavailable, hub_access

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    resp = httpx.Response(401, request=httpx.Request("GET", "https://hub.example/x"))

    def unreachable() -> None:
        try:
            raise httpx.ConnectError("[Errno -2] Name or service not known")
        except httpx.ConnectError as err:  # transformers' wrapping, as it raises it
            raise OSError("We couldn't connect to 'https://huggingface.co'") from err

    for raise_, why in [
        (unreachable, "is unreachable and it is not in the cache"),
        (lambda: (_ for _ in ()).throw(GatedRepoError("gated", response=resp)), "gated"),
        (lambda: (_ for _ in ()).throw(RepositoryNotFoundError("no", response=resp)), "no such"),
    ]:
        with pytest.raises(HubUnavailable, match=why), hub_access("the x", "org/x", "set x"):
            raise_()
    with pytest.raises(KeyError), hub_access("the x", "org/x", "set x"):
        raise KeyError("not a fetch error: left as it is")
