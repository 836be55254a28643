# The embedded default behind `make demo`: a real federation of a real lerobot policy.
# A tiny SmolVLA (lerobot's own SmolVLA code with a tiny SmolVLM config and a locally
# trained tokenizer) fine-tuned at 2 sites on a synthetic LIBERO-like dataset (two cameras,
# 8-d state, 7-d action, 4 tasks), server + 2 site processes on loopback. `decent-vla demo`
# builds both assets under .dvla/assets/ on first use (offline, seconds).
name: demo
backend:
  name: lerobot
  policy: smolvla
  pretrained: .dvla/assets/tiny-smolvla
  scope: full
  device: cpu
  batch_size: 4
  torch_threads: 1
data:
  repo_id: .dvla/assets/libero-synth
  partitioning:
    scheme: task_round_robin  # site-0: tasks 0, 2; site-1: tasks 1, 3
    num_clients: 2
    seed: 0
    val_fraction: 0.25
fl:
  execution: local
  strategy: {name: fedavg}
  rounds: 3
  local_steps: 20
transfer:
  chunk_size_bytes: 1048576
  compression: zstd_byte_shuffle
server:
  done_grace_s: 10
