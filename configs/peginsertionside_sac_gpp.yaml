# PegInsertionSide-v1 with SAC and the GPP pose head (gpp_pose_tanh).
# ManiSkill3 on the CPU sim (needs a Vulkan device, see README). The head's
# translation and gripper live in (-1, 1), the scale of the 'delta' action mode.
# Train: bpp train --config configs/peginsertionside_sac_gpp.yaml
run_id: peginsertionside-sac-gpp
seed: 0
env:
  name: PegInsertionSide-v1
  action_mode: delta
  num_envs: 1
algo: sac
head:
  kind: gpp_pose_tanh
sac:
  # Stable-Baselines3's defaults (256x256 ReLU actor and twin critics), except
  # the discount and the initial temperature below.
  learning_rate: 3.0e-4
  buffer_size: 1000000
  batch_size: 256
  tau: 0.005
  # ManiSkill's own SAC baselines use 0.8 for its tabletop tasks: a dense reward
  # every control step, and the episode ends on success.
  gamma: 0.8
  learning_starts: 100
  # SB3's schedule: one gradient step per vector step of each actor, which
  # with num_envs 1 is one per transition (replay_ratio 1.0).
  train_freq: 1
  gradient_steps: 1
  n_critics: 2
  # Rewards lie in [-1, 0] per step (normalized dense minus 1, docs/maniskill.md).
  # SB3's initial alpha of 1 makes the entropy bonus drown them for thousands of
  # updates; 0.01 lets the reward be heard, and alpha still adapts.
  ent_coef: auto_0.01
  net:
    encoder: flatten
    hidden: [256, 256]
    activation: relu
total_steps: 1000000
eval_every: 20000
eval_episodes: 10
checkpoint_every: 50000
log_every: 2048
threads: 1
