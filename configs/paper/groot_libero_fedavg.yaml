# Paper Table I, GR00T N1.7 (3.1 B), row 'Federated' (FedAvg, K=8).
# Also Table II row 'Action head (full)'.
# GR00T's published recipe: only the DiT action head trains and is federated;
# the backbone stays frozen (backend.outside_scope: frozen, the default).
# Convergence figure (Sec. V-B): evaluated every 20 rounds up to round 140.
# Reference benchmark (paper Sec. IV-B): LIBERO, 40 tasks, 1,693 episodes, 273,465 frames;
# K=8 clients by deterministic task round-robin (5 disjoint tasks each); 250 local steps
# per round with AdamW at the policy's published preset (backend.lr unset); every score is
# all 40 tasks x 10 episodes = 400 episodes, reported as the best over evaluated rounds.

name: groot_libero_fedavg
backend:
  name: lerobot
  policy: groot
  pretrained: nvidia/GR00T-N1.7-3B
  scope: action_head
data:
  repo_id: HuggingFaceVLA/libero
  partitioning:
    scheme: task_round_robin  # client k owns tasks k, k+8, ..., k+32
    num_clients: 8
    seed: 0
fl:
  execution: grpc
  strategy: {name: fedavg}
  rounds: 140
  local_steps: 250
eval:
  benchmark:
    name: libero
    suites: [libero_spatial, libero_object, libero_goal, libero_10]
  n_episodes_per_task: 10
  every_n_rounds: 20
  replan_steps: 16  # GR00T replans every 16 steps
