# SAC with the tangent-space Gaussian (gpp_tangent: a Gaussian rotation vector,
# radially tanh-bounded below pi, exp-mapped to a unit quaternion) on Wahba;
# otherwise identical to configs/wahba_sac_bpp.yaml (see its notes).
run_id: wahba-sac-tangent
seed: 0
env:
  name: bpp/Wahba-v0
  num_envs: 8
  wahba:
    n_matches: 32
    noise_sigma: 0.01
    max_angle_deg: 180.0
algo: sac
head:
  kind: gpp_tangent
sac:
  learning_rate: 1.0e-3
  buffer_size: 20000
  batch_size: 64
  learning_starts: 256
  # One gradient step per received transition, 8 per vector step of the 8
  # envs: the rate this run was tuned at. SB3's train_freq=1, gradient_steps=1
  # would mean one step per vector step, 8x fewer (replay_ratio 0.125).
  replay_ratio: 1.0
  n_critics: 1
  ent_coef: auto_0.01
  net:
    encoder: pointnet
    pointnet:
      conv_widths: [16, 32, 64]
      head_widths: [64]
      features_dim: 64
    hidden: [64, 64]
# The service (bpp launch): Wahba's envs are far cheaper than SAC's updates, so
# unpaced actors would outrun the learner many times over and take its cores
# on a small machine. Small batches, and at most 2 of them waiting in the
# learner per actor (flow control; an absent learner is never waited for).
actor:
  steps_per_batch: 4
  max_unconsumed: 2
total_steps: 15000
eval_every: 2500
eval_episodes: 500
log_every: 1000
threads: 1
