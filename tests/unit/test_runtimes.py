"""fl.execution's runtimes: Flower and NVFlare are optional extras, so a run that asks for
one this environment lacks is refused with the command that installs it; the config
itself loads anywhere (it can be planned and partitioned without the runtime)."""

from __future__ import annotations

from importlib.machinery import ModuleSpec
from pathlib import Path
from typing import get_args

import pytest

from dvla.common import runtimes
from dvla.common.config import ConfigError, experiment_model, load_config
from dvla.common.plugins import registry
from dvla.common.runtimes import RuntimeUnavailable, require_runtime

FIG3 = Path(__file__).resolve().parents[2] / "configs" / "paper" / "fig3_smolvla_libero_fl.yaml"


def _installed(*modules: str):  # type: ignore[no-untyped-def]
    looked_up: list[str] = []

    def find_spec(name: str) -> ModuleSpec | None:
        looked_up.append(name)
        return ModuleSpec(name, None) if name in modules else None

    find_spec.looked_up = looked_up  # type: ignore[attr-defined]
    return find_spec


def test_every_execution_is_an_installed_runtime() -> None:
    fl = experiment_model().model_fields["fl"].annotation
    assert fl is not None
    execution = fl.model_fields["execution"].annotation
    assert get_args(execution) == registry().names("runtime")
    assert set(registry().names("runtime")) >= {"local", "grpc", "flower", "nvflare"}


@pytest.mark.parametrize(
    ("name", "module", "title"),
    [("flower", "flwr", "Flower"), ("nvflare", "nvflare", "NVIDIA FLARE")],
)
def test_a_missing_runtime_is_refused_with_the_install_command(
    monkeypatch: pytest.MonkeyPatch, name: str, module: str, title: str
) -> None:
    monkeypatch.setattr(runtimes, "find_spec", _installed())
    with pytest.raises(RuntimeUnavailable) as info:
        require_runtime(name)
    message = str(info.value)
    assert isinstance(info.value, ConfigError)  # decent-vla run exits 2 (usage)
    assert message.startswith(f"fl.execution is {name!r}, but {title} is not installed here")
    assert f"the {module!r} package cannot be imported" in message
    assert f"pip install 'decent-vla[{name}]'" in message
    assert f".venv/bin/pip install -e '.[{name}]'" in message
    assert "make install, which installs both flower and nvflare" in message


@pytest.mark.parametrize(("name", "module"), [("flower", "flwr"), ("nvflare", "nvflare")])
def test_an_installed_runtime_passes(
    monkeypatch: pytest.MonkeyPatch, name: str, module: str
) -> None:
    find_spec = _installed(module)
    monkeypatch.setattr(runtimes, "find_spec", find_spec)
    assert require_runtime(name).module == module
    assert find_spec.looked_up == [module]


@pytest.mark.parametrize("name", ["local", "grpc"])
def test_our_own_runtime_needs_no_extra(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    find_spec = _installed()
    monkeypatch.setattr(runtimes, "find_spec", find_spec)
    assert require_runtime(name).module is None
    assert find_spec.looked_up == []


def test_an_unknown_runtime_names_the_valid_ones() -> None:
    with pytest.raises(
        ValueError, match=r"unknown runtime 'ray'; valid runtimes: flower, grpc, local, nvflare"
    ):
        require_runtime("ray")


def test_a_flower_config_loads_without_flower(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtimes, "find_spec", _installed())
    cfg = load_config(FIG3)
    assert (cfg.fl.execution, cfg.fl.runtime_mode) == ("flower", "simulation")
    with pytest.raises(RuntimeUnavailable, match=r"pip install 'decent-vla\[flower\]'"):
        require_runtime(cfg.fl.execution)
