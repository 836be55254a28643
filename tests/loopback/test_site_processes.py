"""A site that trains as two data-parallel processes (`dvla-client --processes 2`, gloo).

Real dvla-server and dvla-client processes; the client starts its second rank itself.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml

from dvla.common.safetensors_flat import read_arrays
from tests.faults.harness import wait_for
from tests.procs import decent_vla, start_client, start_server

pytestmark = [pytest.mark.loopback, pytest.mark.lerobot]

SITE = "site-0"

# Test only, the two things that make a batch's gradient depend on how it is split over
# processes (both are lerobot-train's behaviour under several GPUs as well):
# - SmolVLA's flow-matching noise and time: each rank draws them from the same seed, so
#   two ranks of 2 samples do not draw what one process of 4 does; they are fixed here;
# - SmolVLA's loss is a mean over the batch's unpadded action steps, so each rank divides
#   by its own count (samples near an episode's end are padded), and DDP averages those
#   means; here the loss is the mean of the per-sample losses, which splits exactly.
# What stays is what the site does: the ranks, the sharded loader, DDP's all-reduce.
FIXED_DRAWS = """
import torch
from lerobot.policies.smolvla import modeling_smolvla as m

m.VLAFlowMatching.sample_noise = lambda self, shape, device: torch.zeros(shape, device=device)
m.VLAFlowMatching.sample_time = (
    lambda self, bsize, device: torch.full((bsize,), 0.5, dtype=torch.float32, device=device)
)
_forward = m.SmolVLAPolicy.forward


def forward(self, batch, noise=None, time=None, reduction="mean"):
    per_sample, out = _forward(self, batch, noise, time, reduction="none")
    return (per_sample if reduction == "none" else per_sample.mean()), out


m.SmolVLAPolicy.forward = forward
"""


@pytest.fixture(scope="module")
def assets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from dvla.client.dataset import make_synthetic_libero
    from dvla.tiny import build_tiny_policy

    root = tmp_path_factory.mktemp("processes")
    data = make_synthetic_libero(
        root / "data", num_tasks=2, episodes_per_task=2, frames_per_episode=12
    )
    patch = root / "fixed-draws"
    patch.mkdir()
    (patch / "sitecustomize.py").write_text(FIXED_DRAWS)
    return {
        "data": data,
        "smolvla": build_tiny_policy("smolvla", root / "smolvla", data),
        "patch": patch,
    }


def _experiment(assets: dict[str, Path], tmp: Path, local_steps: int) -> tuple[Path, Path]:
    cfg = {
        "name": "processes",
        "backend": {
            "name": "lerobot",
            "policy": "smolvla",
            "pretrained": str(assets["smolvla"]),
            "device": "cpu",
            "batch_size": 4,  # one optimizer step's batch: 2 per process under --processes 2
            "lr": 1e-2,
            # Adam's update is about lr * sign(g) where a gradient is tiny, so float noise in
            # the all-reduce flips such elements by 2 lr. A large eps makes the update
            # lr * m / (sqrt(v) + 1), linear in the gradient, and the comparison well posed.
            "optimizer": {"eps": 1.0},
        },
        "data": {"repo_id": str(assets["data"]), "partitioning": {"num_clients": 1}},
        "fl": {"rounds": 1, "local_steps": local_steps},
        "transfer": {"chunk_size_bytes": 65536},
        "server": {"done_grace_s": 10},
    }
    config = tmp / "exp.yaml"
    config.write_text(yaml.safe_dump(cfg))
    partition = tmp / "partition.json"
    r = decent_vla("partition", str(config), str(partition))
    assert r.returncode == 0, r.stderr
    return config, partition


def _federation(assets, tmp: Path, procs: list, local_steps: int, env=None):  # type: ignore[no-untyped-def]
    config, partition = _experiment(assets, tmp, local_steps)
    server = start_server(
        config, tmp / "server", tmp, extra=["--partition", str(partition), "--bootstrap-site", SITE]
    )
    procs.append(server)
    client = start_client(
        server.ready["grpc_address"], SITE, tmp / SITE, tmp, extra=["--processes", "2"], env=env
    )
    procs.append(client)
    return config, partition, server, client


def _rank1_pid(state_dir: Path) -> int:
    return int((state_dir / "ranks" / "rank-1.pid").read_text())


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # A zombie (exited, not reaped yet) counts as gone.
    return Path(f"/proc/{pid}/stat").read_text().split(") ")[1].startswith("Z")


def _log_has(proc, text: str) -> bool:  # type: ignore[no-untyped-def]
    return text in proc.log.read_text(errors="replace")


def test_two_processes_give_the_delta_of_one_with_the_same_batch(
    assets, tmp_path: Path, procs: list, monkeypatch: pytest.MonkeyPatch
) -> None:  # type: ignore[no-untyped-def]
    env = {"PYTHONPATH": os.pathsep.join([str(assets["patch"]), os.environ.get("PYTHONPATH", "")])}
    config, partition, server, client = _federation(assets, tmp_path, procs, 3, env)
    assert client.wait(timeout=300) == 0, client.tail()
    assert server.wait(timeout=60) == 0, server.tail()
    ckpt = tmp_path / "server" / "checkpoints"
    init = read_arrays(ckpt / "round-000000" / "master.safetensors")
    after = read_arrays(ckpt / "round-000001" / "master.safetensors")
    log = client.log.read_text()
    assert '"processes": 2' in log and '"rank": 1' in log  # two ranks trained

    # The same site, round and global batch in one process, here.
    from lerobot.policies.smolvla import modeling_smolvla as m

    from dvla.client.backend import TrainPlan
    from dvla.client.backends import SiteData, build_backend
    from dvla.common.config import load_config
    from dvla.common.partition import PartitionManifest
    from dvla.common.tensors import bf16_bits_to_f32, f32_to_bf16_bits

    # The same patches as the site's (FIXED_DRAWS), in this process; monkeypatch first
    # records the originals, which it puts back after the test.
    for cls, name in (
        (m.VLAFlowMatching, "sample_noise"),
        (m.VLAFlowMatching, "sample_time"),
        (m.SmolVLAPolicy, "forward"),
    ):
        monkeypatch.setattr(cls, name, getattr(cls, name))
    exec(FIXED_DRAWS, {})
    entry = PartitionManifest.from_json(partition.read_text()).client(SITE)
    data = SiteData(None, list(entry.train_episodes), list(entry.val_episodes) or None)
    one = build_backend(load_config(config), site_id=SITE, data=data, state_dir=tmp_path / "one")
    assert one.processes == 1 and one.batch_size == 4
    g = one.get_scope()
    # The site trained from the broadcast global, which is the master rounded to bf16.
    one.set_scope({k: bf16_bits_to_f32(f32_to_bf16_bits(v)).reshape(v.shape) for k, v in g.items()})
    delta = one.train(TrainPlan(round=1, local_steps=3)).delta
    assert delta is not None
    worst, scale = 0.0, 0.0
    for name, d in delta.items():
        np.testing.assert_array_equal(init[name], g[name], err_msg=name)  # same start
        got = after[name] - init[name]  # the two-process site's delta, through bf16
        # bf16 keeps 8 significant bits: the deltas agree to its rounding of either side.
        np.testing.assert_allclose(got, d, rtol=2**-7, atol=1e-7, err_msg=name)
        worst = max(worst, float(np.abs(got - d).max()))
        scale = max(scale, float(np.abs(d).max()))
    assert scale > 1e-4, "the round moved nothing: the comparison would be empty"
    print(f"largest |delta_2proc - delta_1proc| {worst:.3g} of deltas up to {scale:.3g}")


def test_a_dead_rank_and_sigterm_stop_the_site_which_resumes(
    assets, tmp_path: Path, procs: list
) -> None:  # type: ignore[no-untyped-def]
    """One federation, the site stopped twice mid-round: by one rank's death (exit 1),
    then by SIGTERM (exit 3, every rank told to stop); restarted each time as systemd
    would, it takes the round up again and the experiment ends."""
    _config, _partition, server, client = _federation(assets, tmp_path, procs, 12)

    def training(site, starts: int) -> None:  # type: ignore[no-untyped-def]
        # A restarted site's log goes on in the same file: count the starts.
        def seen() -> bool:
            return site.log.read_text(errors="replace").count('"rank.train_start"') >= starts

        wait_for(seen, 240, f"rank 1 training (start {starts})", [site])

    def restart():  # type: ignore[no-untyped-def]
        site = start_client(
            server.ready["grpc_address"],
            SITE,
            tmp_path / SITE,
            tmp_path,
            extra=["--processes", "2"],
        )
        procs.append(site)
        return site

    training(client, 1)
    os.kill(_rank1_pid(tmp_path / SITE), signal.SIGKILL)
    assert client.wait(timeout=120) == 1, client.tail()  # 1: restarted by systemd
    assert "training process rank 1 of 2 exited (signal SIGKILL)" in client.log.read_text()

    second = restart()  # the round is trained again
    training(second, 2)
    rank1 = _rank1_pid(tmp_path / SITE)
    second.popen.send_signal(signal.SIGTERM)
    assert second.wait(timeout=120) == 3, second.tail()  # 3: interrupted
    wait_for(lambda: _gone(rank1), 30, "rank 1 to exit")
    assert '"rank.stopped"' in second.log.read_text()  # told to stop, not killed

    third = restart()
    assert third.wait(timeout=300) == 0, third.tail()
    assert server.wait(timeout=60) == 0, server.tail()
    assert (tmp_path / "server" / "checkpoints" / "round-000001").is_dir()
