# The default run (`make run`): SAC with the Bingham policy (BPP) on the Wahba
# problem, sized for a 2-core CPU (about 5 minutes; see the README).
#
# Departures from the paper's set-up, all for CPU time: 32 vector pairs per
# problem instead of 100, the `small`-like PointNet (convs 6->16->32->64,
# head 64->64, then a 64x64 MLP; full widths cost ~35x more), batch 64, one
# critic (as the original Wahba run, n_critics=1), learning rate 1e-3 and an
# initial temperature of 0.01. With the paper's ent_coef='auto_0.1' and lr
# 3e-4 the critic has not yet learned how the reward depends on the action
# when the entropy bonus has already pushed the Bingham to uniform (z -> 0),
# where d z / d v = z vanishes and the policy stays uniform for thousands of
# updates (measured here).
# A uniform random rotation scores -6 on average; the best fixed rotation
# (the identity) scores -4.
run_id: wahba-sac-bpp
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
  kind: bpp_rotation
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
# An interrupted `make run` continues from here with `make resume`.
checkpoint_every: 2500
eval_episodes: 500
log_every: 1000
threads: 1
