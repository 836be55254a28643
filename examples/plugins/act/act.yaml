# lerobot's ACT at 2 sites (the dvla-act plugin): `pip install -e examples/plugins/act`
# (make install does), then, in the directory to run from, build the two assets it names:
#   decent-vla make-dataset act-assets/data
#   decent-vla make-tiny act act-assets/tiny-act --dataset act-assets/data
#   decent-vla run PATH/TO/act.yaml
name: act-tiny
backend:
  name: lerobot
  policy: act
  pretrained: act-assets/tiny-act
  scope: full
  device: cpu
  batch_size: 2
data:
  repo_id: act-assets/data
  partitioning: {num_clients: 2}
fl:
  rounds: 2
  local_steps: 2
server: {done_grace_s: 10}
