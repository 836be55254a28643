"""`dvla-client --processes N`: what is refused before a rank starts, and why."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from dvla.client.backends import SiteData
from dvla.client.main import build_parser, start_ranks
from dvla.common.config import ConfigError, parse_config


def _args(processes: int) -> argparse.Namespace:
    return argparse.Namespace(processes=processes, site_id="site-0")


@pytest.mark.parametrize("text", ["0", "-1", "two", "65"])
def test_a_process_count_outside_1_to_64_is_a_usage_error(text: str, capsys) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--server", "h:1", "--site-id", "s", "--state-dir", "d",
                                   "--processes", text])  # fmt: skip
    assert exc.value.code == 2
    assert f"{text!r} is not a process count from 1 to 64" in capsys.readouterr().err


def test_one_process_starts_no_ranks(tmp_path: Path) -> None:
    exp = parse_config({"name": "x", "backend": {"name": "numpy"}})
    assert start_ranks(_args(1), exp, SiteData(None), tmp_path) is None
    assert not (tmp_path / "ranks").exists()


def test_only_the_lerobot_backend_trains_as_several_processes(tmp_path: Path) -> None:
    exp = parse_config({"name": "x", "backend": {"name": "numpy"}})
    with pytest.raises(ConfigError, match=r"only the lerobot backend .* backend is 'numpy'"):
        start_ranks(_args(2), exp, SiteData(None), tmp_path)
    assert not (tmp_path / "ranks").exists()  # refused before a rank was started


def test_a_batch_that_does_not_split_over_the_processes_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("lerobot")
    exp = parse_config(
        {
            "name": "x",
            "backend": {"name": "lerobot", "pretrained": "x", "batch_size": 4, "device": "cpu"},
            "data": {"repo_id": "x"},
        }
    )
    with pytest.raises(ConfigError, match=r"batch_size is 4.*divides 4.*multiple of 3"):
        start_ranks(_args(3), exp, SiteData(None), tmp_path)
    assert not (tmp_path / "ranks").exists()
