# Worked example, not a paper experiment: central differential privacy with its noise
# added in shares by the sites, under secure aggregation, on the numpy backend at three
# in-process sites. Read it with docs/privacy.md; check what it costs before running it:
#
#   decent-vla run configs/examples/privacy_dp_secagg.yaml --dry-run
#
# prints the epsilon the planned rounds spend and the round, if any, that would pass
# privacy.target_epsilon. The model is configs/tests/numpy_2sites.yaml with a third site.

name: privacy_dp_secagg
backend:
  name: numpy
  shapes: [[64, 48], [48], [7, 64]]  # 3,568 parameters
  lr: 0.1
  seed: 0
data:
  partitioning:
    num_clients: 3  # the pool: the sampling rate is drawn / 3
    seed: 0
fl:
  execution: local
  strategy: {name: fedavg}  # mean-based: median, trimmed mean and Krum are refused
  rounds: 10  # T: each round is one more Gaussian mechanism charged to the accountant
  local_steps: 2
  # q = drawn / pool. 1.0 draws every live site each round: no amplification by
  # sampling is claimed, and the accounting is exact (below 1.0 the fixed-size draw
  # is accounted as Poisson sampling at the same rate).
  fraction_fit: 1.0
  # fl.min_sites is left at its default, every site: a round opens with all three and
  # closes once all three uploaded. A site that dies after its upload is unmasked
  # around (secure_aggregation.threshold). min_sites: 2 would let rounds open, and
  # spend the budget, with two sites, before the third has even registered.
transfer:
  chunk_size_bytes: 4096  # the schema's minimum; delta_codec stays bf16 (masked words
  # are 4 bytes an element and incompressible: no lossy codec with secure aggregation)
privacy:
  mechanism: gaussian  # DP-FedAvg: clip each site's update, add Gaussian noise to the sum
  mode: central  # the unit is the site; the guarantee holds for whoever sees the models
  # C, the L2 bound of a site's update. Under secure aggregation the sites clip to it
  # themselves (the server never sees an update). This backend's deltas have a norm of
  # about 16, so 10 clips every update a little; the mean's sensitivity is C / K.
  clip_norm: 10.0
  # sigma: the noise's standard deviation over C. Central noise gives the mean of K
  # sites N(0, (sigma C / K)^2) per element (6.7 here); distributed noise, sized for the
  # threshold t so that any t inputs carry all of it, (sigma C)^2 / (t K) (8.2 here):
  # far above this toy model's update, which is why DP wants many sites per round.
  # 2.0 costs epsilon 8.09 over 10 rounds.
  noise_multiplier: 2.0
  target_delta: 1.0e-5  # the delta of the (epsilon, delta) reported; keep it << 1/sites
  # The budget: before each round the server asks the accountant what the round would
  # make epsilon, and ends the run complete instead of passing it.
  target_epsilon: 10.0
  accountant: rdp  # dp-accounting's Renyi-DP accountant (pld: tighter, slower)
  secure_aggregation:
    # Shares needed to unmask around a site that died after uploading; 2 of 3 (the
    # default, ceil(2/3 of the round's sites)) lets one such site go. A server that
    # colludes with 2 sites can unmask the third: the threshold is also that bound.
    threshold: 2
    # The largest |element| of a site's (clipped, noised) delta the field encodes;
    # elements past it are clipped (the site logs secagg.clipped). With distributed
    # noise each site adds sigma C / sqrt(t) = 14.1 per element before masking, so keep
    # max_abs above C + 6 x that (95): 100 gives the fixed-point scale 2^24, a step of
    # 6e-8.
    max_abs: 100.0
    # distributed: each site adds a 1/t share of the noise's variance before masking,
    # so even the server never sees the sum without noise; central: the server noises
    # the unmasked sum (it sees that sum exactly).
    noise: distributed
    unmask_timeout_s: 60.0  # how long the server waits for the sites' reveals
