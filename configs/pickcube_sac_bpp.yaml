# PickCube-v1 with SAC and the BPP pose head (bpp_pose_tanh), next-best-pose actions.
# ManiSkill3 on the CPU sim (needs a Vulkan device, see README). An action is an
# absolute TCP target pose in the base frame: the arm moves there and settles,
# then the gripper acts. The head's translation lives in the task's workspace
# (where the cube and the goal can be, plus 5 cm). A scripted policy solves it in
# 3 actions (above the cube; down to it and close; carry it to the goal);
# episodes are 8 actions long.
# The reward is ManiSkill's normalized dense reward minus 1, and success ends the
# episode, so every action before success costs (docs/maniskill.md).
# Train: bpp train --config configs/pickcube_sac_bpp.yaml
run_id: pickcube-sac-bpp
seed: 0
env:
  name: PickCube-v1
  action_mode: next_best_pose
  # Four simulators per actor, stepped in turn with one policy call for all four:
  # the policy's per-call cost, most of a Bingham head's, is then shared
  # (benchmarks/envs.py: a BPP actor spent 0.85 of its time in the envs with one,
  # 0.95 with four).
  num_envs: 4
algo: sac
head:
  kind: bpp_pose_tanh
sac:
  # Stable-Baselines3's defaults (256x256 ReLU actor and twin critics), except
  # the discount and the initial temperature below.
  learning_rate: 3.0e-4
  buffer_size: 1000000
  batch_size: 256
  tau: 0.005
  # A few actions to success: ManiSkill's own SAC baseline uses 0.8 on PickCube.
  gamma: 0.8
  learning_starts: 1000
  # One gradient step per transition, whatever the number of envs (SB3's
  # train_freq 1 and gradient_steps 1 would be one per vector step of 4).
  replay_ratio: 1.0
  n_critics: 2
  # Rewards lie in [-1, 0] per action. SB3's initial alpha of 1 makes the entropy
  # bonus drown them for thousands of updates; 0.01 lets the reward be heard
  # from the start, and alpha still adapts to the target entropy.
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
total_steps: 50000
eval_every: 5000
eval_episodes: 20
checkpoint_every: 5000
log_every: 1000
threads: 1
