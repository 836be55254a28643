# Paper Fig. real (Sec. Q5), three-site experiment, bar 'Federated': pi0.5 (3.2 B) on
# real SO-101 arms, FedAvg over three colour-pair sites. Paper: 43.3 % against the
# centralized 67.8 % (pi05_so101_3site_centralized.yaml), 60 operator-judged episodes per
# site. The paper rescores these checkpoints in simulation (Isaac Sim + RoboLab, 258
# layouts, cubes shifted 1/3/5 cm, stage-wise success): not reachable here;
# eval/real_to_sim.py is the interface that writes such episodes as trials.
# Tasks (paper Sec. IV): six cube-stacking instructions "put the {X} cube on top of the
# {Y} cube" over the ordered pairs of three colours, 50 demonstrations each (300), every
# task collected at the site that owns it; each of the three sites trains on both
# stacking orders of one colour pair. The paper names neither the colours nor which pair
# a site owns; with red, green, blue (decent-vla make-dataset --shape so101 does this):
#   site-a: red on green, green on red
#   site-b: red on blue, blue on red
#   site-c: green on blue, blue on green
# Scoring: every model on all six tasks at every site, 10 trials per task judged
# pass/fail by the operator (decent-vla trial RUN ...; docs/howto/run-on-real-robots.md);
# decent-vla report builds the per-site bars. No eval block: LIBERO does not apply.
# Recipe: the paper states FedAvg, AdamW and 250 local steps per round and leaves every
# other knob to the policy's preset, so backend.batch_size, backend.lr,
# backend.optimizer and backend.scheduler stay unset: batch size (the paper states none:
# lerobot-train's default, 8), learning rate, betas, eps, weight decay, grad-clip norm
# and the LR schedule are the preset's (`decent-vla run --dry-run` prints the resolved
# values).
# Unstated by the paper, chosen here:
# - fl.rounds: the paper gives no budget for Q5; 40 rounds = 10,000 local steps a site
#   (80,000 samples at batch 8: about 1.8 passes over a site's 100 demonstrations if a
#   demonstration is ~15 s at 30 fps, 45,000 frames). Change it to your data; both files
#   of the pair must keep the same value so that the two models take the same steps.
# - the hub ids of data.site_sources are placeholders: each site records its own with
#   lerobot-record and names it here (sites decent-vla starts) or with
#   `dvla-client --data` (a remote site, the usual case with execution grpc).
# - data.features: what lerobot-record writes for an SO-101 follower (6 joints, named
#   <joint>.pos, degrees, gripper 0-100) with two OpenCV cameras at its usual 640x480;
#   the camera keys are the names given in --robot.cameras (overhead, wrist). A site
#   whose dataset differs is refused at registration (feature_mismatch).
# - data.normalization: pooled, one normalizer for the global policy pooled from the
#   sites' own statistics (no frame leaves a site); per_site is the lever the paper's
#   open problem asks for (each site's personalized export carries its own).

name: pi05_so101_3site_fedavg
backend:
  name: lerobot
  policy: pi05
  pretrained: lerobot/pi05_base
  # pi0.5 checkpoints read observation.images.base_0_rgb / left_wrist_0_rgb /
  # right_wrist_0_rgb: the overhead view becomes the base camera and the wrist camera
  # the left wrist; pi0.5 pads the absent right wrist with a masked image, so
  # empty_cameras stays 0. State and action (6-d) are padded to max dims (32).
  rename_map:
    observation.images.overhead: observation.images.base_0_rgb
    observation.images.wrist: observation.images.left_wrist_0_rgb
  scope: full
data:
  partitioning:
    scheme: site_owned  # no split: each site trains on the pair it collected
    num_clients: 3
  site_sources:  # placeholders: your labs' lerobot-record datasets
    site-a: your-lab/so101_stack_site_a
    site-b: your-lab/so101_stack_site_b
    site-c: your-lab/so101_stack_site_c
  features:
    observation.state: [6]
    action: [6]
    observation.images.overhead: [480, 640, 3]
    observation.images.wrist: [480, 640, 3]
  normalization: pooled
fl:
  execution: grpc
  sites: [site-a, site-b, site-c]
  strategy: {name: fedavg}
  rounds: 40
  local_steps: 250
