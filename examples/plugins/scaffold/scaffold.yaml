# SCAFFOLD (Karimireddy et al., 2020) on the numpy backend: `pip install -e
# examples/plugins/scaffold` (make test does), then
# `decent-vla run examples/plugins/scaffold/scaffold.yaml`.
name: scaffold-numpy
backend: {name: numpy, shapes: [[256, 64], [64]], lr: 0.2}
data:
  partitioning: {num_clients: 2}
fl:
  rounds: 3
  local_steps: 3
  strategy: {name: scaffold}
