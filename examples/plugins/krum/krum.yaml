# Krum (Blanchard et al., 2017) on the numpy backend: `pip install -e examples/plugins/krum`
# (make test does), then `decent-vla run examples/plugins/krum/krum.yaml`.
name: krum-numpy
backend: {name: numpy, shapes: [[256, 64], [64]], lr: 0.5}
data:
  partitioning: {num_clients: 2}
fl:
  rounds: 2
  local_steps: 2
  strategy: {name: krum, num_malicious: 0, num_selected: 1}
