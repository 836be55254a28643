# Paper Table III, SmolVLA (0.45 B), row 'Action head': only the action head is federated;
# every client fully fine-tunes and keeps its backbone personal
# (backend.outside_scope: personal). Personalized success: each client's own
# model scored on the five tasks it owns (eval.personalized), 10 episodes each,
# so the eight clients together still give 400 episodes.
# Matched 100-round budget (paper Sec. IV-B).
# Reference benchmark (paper Sec. IV-B): LIBERO, 40 tasks, 1,693 episodes, 273,465 frames;
# K=8 clients by deterministic task round-robin (5 disjoint tasks each); 250 local steps
# per round with AdamW at the policy's published fine-tuning preset; every score is
# all 40 tasks x 10 episodes = 400 episodes, reported as the best over evaluated rounds.
# Recipe: the paper states AdamW and 250 local steps and leaves every other knob to the
# policy's preset, so backend.batch_size, backend.lr, backend.optimizer and
# backend.scheduler stay unset: batch size (the paper states none: lerobot-train's
# default, 8), learning rate, betas, eps, weight decay, grad-clip norm and the LR
# schedule are the preset's (`decent-vla run --dry-run` prints the resolved values).

name: smolvla_libero_personal_action_head
backend:
  name: lerobot
  policy: smolvla
  pretrained: lerobot/smolvla_base
  # lerobot/smolvla_base reads observation.images.camera1..3 (SO-100 names): LIBERO's
  # agent view and wrist camera become camera1 and camera2, and camera3, which LIBERO
  # lacks, is a padded, masked view (empty_cameras), as in lerobot's SmolVLA LIBERO recipe.
  # State (8-d) and action (7-d) come from the dataset and are padded to max dims (32).
  rename_map:
    observation.images.image: observation.images.camera1
    observation.images.image2: observation.images.camera2
  empty_cameras: 1
  scope: action_head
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
  replan_steps: 10
  personalized: true  # each site's model on the 5 tasks it owns
