# Paper Fig. real (Sec. Q5), two-site experiment, bar 'Centralized': pi0.5 (3.2 B)
# fine-tuned on the pooled demonstrations of both sites (one client). Paper: 70.8 %
# against the federated 55.0 % (pi05_so101_2site_fedavg.yaml), 60 operator-judged
# episodes per site. The paper trains to convergence without stating a budget; fl.rounds
# matches the federated file so both models take the same number of optimizer steps.
# Tasks: the six of the federated file (all at the one client), 50 demonstrations each.
# Scoring: every model on all six tasks at every site, 10 trials per task judged
# pass/fail by the operator (decent-vla trial RUN ...); decent-vla report RUN_FED RUN_CENT
# builds the per-site bars, federated against centralized. No eval block.
# The pooled dataset is the sites' recordings merged as they are (each arm's own
# calibration kept, as centralizing the files would), with lerobot 0.6.1's merge tool:
#   lerobot-edit-dataset --new_repo_id your-lab/so101_stack_2site_pooled \
#     --new_root /data/so101_stack_2site_pooled --operation.type merge \
#     --operation.repo_ids "['your-lab/so101_stack_site_a', 'your-lab/so101_stack_site_b']"
# (add --operation.roots "['/data/site_a', '/data/site_b']" for local copies). Its
# meta/stats.json, which lerobot computes over the merged frames, is the normalizer;
# decent-vla make-dataset --shape so101 --split tasks writes the same union as pooled/.
# Recipe: the paper states AdamW and 250 local steps per round and leaves every
# other knob to the policy's preset, so backend.batch_size, backend.lr,
# backend.optimizer and backend.scheduler stay unset: batch size (the paper states none:
# lerobot-train's default, 8), learning rate, betas, eps, weight decay, grad-clip norm
# and the LR schedule are the preset's (`decent-vla run --dry-run` prints the resolved
# values).
# Unstated by the paper, chosen here: fl.rounds (40, as the federated file); the hub id
# (a placeholder: the merge's --new_repo_id).

name: pi05_so101_2site_centralized
backend:
  name: lerobot
  policy: pi05
  pretrained: lerobot/pi05_base
  # overhead -> base camera, wrist -> left wrist; pi0.5 masks the absent right wrist
  # (empty_cameras 0). State and action (6-d) are padded to max dims (32).
  rename_map:
    observation.images.overhead: observation.images.base_0_rgb
    observation.images.wrist: observation.images.left_wrist_0_rgb
  scope: full
data:
  repo_id: your-lab/so101_stack_2site_pooled  # placeholder: the merged dataset above
  partitioning:
    scheme: task_round_robin  # all six tasks at the one client
    num_clients: 1
    seed: 0
fl:
  execution: grpc
  strategy: {name: fedavg}
  rounds: 40
  local_steps: 250
