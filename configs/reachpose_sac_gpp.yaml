# ReachPose-v1 with SAC and the GPP pose head (gpp_pose_tanh), next-best-pose actions.
# ManiSkill3 on the CPU sim (needs a Vulkan device, see README). An action is an
# absolute TCP target pose in the base frame; the head's translation lives in the
# task's workspace (the target box plus 5 cm), taken from the env's action space.
# One action can solve an episode (send the target); episodes are 5 actions long.
# Train: bpp train --config configs/reachpose_sac_gpp.yaml
run_id: reachpose-sac-gpp
seed: 0
env:
  name: ReachPose-v1
  action_mode: next_best_pose
  # Four simulators per actor, stepped in turn with one policy call for all four:
  # the policy's per-call cost, most of a Bingham head's, is then shared
  # (benchmarks/envs.py: a BPP actor spent 0.85 of its time in the envs with one,
  # 0.95 with four).
  num_envs: 4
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
  # The horizon is one to a few actions: gamma 0.5 weighs the next action by half
  # and the fifth by 1/16, where 0.99 would make the value mostly a guess about
  # far-off steps that never come.
  gamma: 0.5
  learning_starts: 500
  # One gradient step per transition, whatever the number of envs (SB3's
  # train_freq 1 and gradient_steps 1 would be one per vector step of 4).
  replay_ratio: 1.0
  n_critics: 2
  # Rewards lie in [-1, 0] per action. SB3's initial alpha of 1 makes the entropy
  # bonus (about 6 nats) drown them for thousands of updates; 0.01 lets the
  # reward be heard from the start, and alpha still adapts to the target entropy.
  ent_coef: auto_0.01
  net:
    encoder: flatten
    hidden: [256, 256]
    activation: relu
# The service (bpp launch): a next-best-pose action is a whole hold (about 12
# control steps); 4 vector steps of 4 envs keep a batch, and so the policy lag and
# an actor's time to stop, well under a second. At most 2 batches per actor wait in
# the learner (flow control), so that on a small machine actors do not take the
# learner's cores to make data it would drop.
actor:
  steps_per_batch: 4
  max_unconsumed: 2
total_steps: 20000
eval_every: 2000
eval_episodes: 20
checkpoint_every: 5000
log_every: 1000
threads: 1
