"""Evaluation runs on the device the experiment trains on (paper runs: auto, CUDA there)."""

from __future__ import annotations

import pytest

from dvla.common.config import parse_config
from dvla.eval.command import eval_device

torch = pytest.importorskip("torch")
CUDA = torch.cuda.is_available()


def _exp(device: str):  # type: ignore[no-untyped-def]
    return parse_config(
        {
            "name": "dev",
            "backend": {
                "name": "lerobot",
                "policy": "smolvla",
                "pretrained": "x",
                "device": device,
            },
            "data": {"repo_id": "d"},
        }
    )


def test_a_run_is_evaluated_on_its_training_device() -> None:
    assert eval_device(None, _exp("cpu")) == "cpu"
    assert eval_device(None, _exp("auto")) == ("cuda" if CUDA else "cpu")
    assert eval_device(None, None) == ("cuda" if CUDA else "cpu")  # a bare pretrained dir
    assert eval_device("cpu", _exp("auto")) == "cpu"  # --device wins


def test_the_in_run_evaluation_leaves_the_device_to_the_run() -> None:
    from dvla.eval.command import EvalRequest
    from dvla.experiment.cli import build_parser

    args = build_parser().parse_args(["eval", "runs/x", "--round", "3", "--quiet"])
    assert args.device is None and EvalRequest(target=args.target).device is None


@pytest.mark.skipif(CUDA, reason="checks the refusal on a machine without CUDA")
def test_cuda_without_a_gpu_is_refused_clearly() -> None:
    with pytest.raises(ValueError, match="torch sees no CUDA device; valid here: auto, cpu"):
        eval_device(None, _exp("cuda"))
