# Paper Table III, GR00T N1.7 (3.1 B), row 'Backbone': only the backbone is federated;
# every client fully fine-tunes and keeps its action head personal
# (backend.outside_scope: personal). Personalized success: each client's own
# model scored on the five tasks it owns (eval.personalized), 10 episodes each,
# so the eight clients together still give 400 episodes.
# Matched 100-round budget (paper Sec. IV-B).
# Reference benchmark (paper Sec. IV-B): LIBERO, 40 tasks, 1,693 episodes, 273,465 frames;
# K=8 clients by deterministic task round-robin (5 disjoint tasks each); 250 local steps
# per round with AdamW at the policy's published preset (backend.lr unset); every score is
# all 40 tasks x 10 episodes = 400 episodes, reported as the best over evaluated rounds.

name: groot_libero_personal_backbone
backend:
  name: lerobot
  policy: groot
  pretrained: nvidia/GR00T-N1.7-3B
  scope: backbone
  outside_scope: personal
data:
  repo_id: HuggingFaceVLA/libero
  partitioning:
    scheme: task_round_robin  # client k owns tasks k, k+8, ..., k+32
    num_clients: 8
    seed: 0
fl:
  execution: grpc
  strategy: {name: fedavg}
  rounds: 100
  local_steps: 250
eval:
  benchmark:
    name: libero
    suites: [libero_spatial, libero_object, libero_goal, libero_10]
  n_episodes_per_task: 10
  every_n_rounds: 20
  replan_steps: 16  # GR00T replans every 16 steps
  personalized: true  # each site's model on the 5 tasks it owns
