name: smolvla_libero_fl  # one experiment = one file
backend:                 # policy axis: which VLA
  name: lerobot          #   smolvla | pi05 | groot ...
  lora: {r: 64, alpha: 128}
data:
  repo_id: HuggingFaceVLA/libero
  partitioning:
    scheme: task_round_robin  # deterministic split
    num_clients: 8
fl:
  execution: flower      # local | flower | nvflare
  strategy: {name: fedavg}  # | fedadam | fedprox
  rounds: 100
  local_steps: 250
eval:
  benchmark: {name: libero}
  n_episodes_per_task: 10
