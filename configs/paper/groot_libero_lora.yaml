# Paper Table II, GR00T N1.7 (3.1 B), row 'Action head (LoRA)' (rank 64, alpha 128).
# LoRA on the DiT action head; the backbone stays frozen and the embodiment
# projector trains full-rank. target_modules is left to the groot backend's
# default, which targets the action head.
# Convergence figure (Sec. V-B): evaluated every 20 rounds up to round 140 (dashed).
# Reference benchmark (paper Sec. IV-B): LIBERO, 40 tasks, 1,693 episodes, 273,465 frames;
# K=8 clients by deterministic task round-robin (5 disjoint tasks each); 250 local steps
# per round with AdamW at the policy's published fine-tuning preset; every score is
# all 40 tasks x 10 episodes = 400 episodes, reported as the best over evaluated rounds.
# Recipe: the paper states AdamW and 250 local steps and leaves every other knob to the
# policy's preset, so backend.batch_size, backend.lr, backend.optimizer and
# backend.scheduler stay unset: batch size (the paper states none: lerobot-train's
# default, 8), learning rate, betas, eps, weight decay, grad-clip norm and the LR
# schedule are the preset's (`decent-vla run --dry-run` prints the resolved values).
# GrootConfig's own batch_size (32, the Isaac-GR00T runner's) is a deprecated field that
# lerobot 0.6.1 does not use; set backend.batch_size to train with it.

name: groot_libero_lora
backend:
  name: lerobot
  policy: groot
  pretrained: nvidia/GR00T-N1.7-3B
  # GR00T takes its camera, state and action features from the dataset (LIBERO is a
  # new embodiment to the base checkpoint, whose sidecars name no LIBERO cameras):
  # nothing to rename. The raw NVIDIA checkpoint loads through GrootConfig.base_model_path.
  rename_map: {}
  scope: lora
  lora: {r: 64, alpha: 128}  # paper Sec. IV-B LoRA controls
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
