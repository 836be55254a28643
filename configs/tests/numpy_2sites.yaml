# Test config, not a paper experiment: the numpy backend at two sites, in-process.
# Shapes are small, but the first tensor's bf16 bytes (64 x 48 x 2 = 6,144) exceed the
# 4,096-byte chunk, so the upload and download paths still cross a chunk boundary.

name: numpy_2sites
backend:
  name: numpy
  shapes: [[64, 48], [48], [7, 64]]
  lr: 0.1
  seed: 0
data:
  partitioning:
    num_clients: 2
    seed: 0
fl:
  execution: local
  strategy: {name: fedavg}
  rounds: 3
  local_steps: 2
transfer:
  chunk_size_bytes: 4096  # the schema's minimum
