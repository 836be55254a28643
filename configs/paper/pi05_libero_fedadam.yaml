# Paper Table IV, row 'FedAdam' (Reddi et al. 2021) on pi0.5 full fine-tuning:
# server learning rate 1e-3, matched 100-round budget; the FedAvg row is
# pi05_libero_fedavg.yaml. Reddi et al.'s Algorithm 2 without bias correction (our
# default, bias_correction: false); Flower's FedAdam applies Adam's correction, so at
# lr 1e-3 its steps are 1.25-2.13x shorter over these 100 rounds (docs/explanation/
# aggregation-and-memory.md, "Against Flower's strategies").
# Reference benchmark (paper Sec. IV-B): LIBERO, 40 tasks, 1,693 episodes, 273,465 frames;
# K=8 clients by deterministic task round-robin (5 disjoint tasks each); 250 local steps
# per round with AdamW at the policy's published fine-tuning preset; every score is
# all 40 tasks x 10 episodes = 400 episodes, reported as the best over evaluated rounds.
# Recipe: the paper states AdamW and 250 local steps and leaves every other knob to the
# policy's preset, so backend.batch_size, backend.lr, backend.optimizer and
# backend.scheduler stay unset: batch size (the paper states none: lerobot-train's
# default, 8), learning rate, betas, eps, weight decay, grad-clip norm and the LR
# schedule are the preset's (`decent-vla run --dry-run` prints the resolved values).

name: pi05_libero_fedadam
backend:
  name: lerobot
  policy: pi05
  pretrained: lerobot/pi05_base
  # pi0.5 checkpoints read observation.images.base_0_rgb / left_wrist_0_rgb /
  # right_wrist_0_rgb: LIBERO's agent view and wrist camera become the first two; pi0.5
  # itself pads the absent right wrist with a masked image (openpi's LIBERO layout), so
  # empty_cameras stays 0. State and action are padded to max dims (32).
  rename_map:
    observation.images.image: observation.images.base_0_rgb
    observation.images.image2: observation.images.left_wrist_0_rgb
  scope: full
data:
  repo_id: HuggingFaceVLA/libero
  partitioning:
    scheme: task_round_robin  # client k owns tasks k, k+8, ..., k+32
    num_clients: 8
    seed: 0
fl:
  execution: grpc
  strategy: {name: fedadam, lr: 0.001}
  rounds: 100
  local_steps: 250
eval:
  benchmark:
    name: libero
    suites: [libero_spatial, libero_object, libero_goal, libero_10]
  n_episodes_per_task: 10
  every_n_rounds: 20
  replan_steps: 10
