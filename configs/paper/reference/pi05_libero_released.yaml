# Paper Table I, pi0.5 (3.2 B), row 'Centralized': the publicly released LIBERO
# checkpoint, rescored in our harness at 50 episodes per task (paper Sec. V-A). An
# evaluation-only experiment (eval.only): `decent-vla run` federates nothing and scores
# backend.pretrained as it is; its results are the run's round 0 and
# `decent-vla report --paper-table I` shows it beside the federated run.
# pi05_libero_centralized.yaml is the in-framework equivalent (one client on the pooled
# data, fine-tuned from pi05_base).
# The released checkpoint was fine-tuned on LIBERO: it is scored with its own saved
# pre-processor (its normalization and its own input names), so no rename map is set.

name: pi05_libero_released
backend:
  name: lerobot
  policy: pi05
  pretrained: lerobot/pi05_libero
data:
  repo_id: HuggingFaceVLA/libero  # not read: nothing trains
eval:
  only: true
  benchmark:
    name: libero
    suites: [libero_spatial, libero_object, libero_goal, libero_10]
  n_episodes_per_task: 50
  replan_steps: 10
