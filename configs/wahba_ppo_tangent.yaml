# PPO with the tangent-space Gaussian (gpp_tangent: a Gaussian rotation vector,
# radially tanh-bounded below pi, exp-mapped to a unit quaternion) on Wahba:
# otherwise identical to configs/wahba_ppo_gpp.yaml.
run_id: wahba-ppo-tangent
seed: 0
env:
  name: bpp/Wahba-v0
  num_envs: 8
  wahba:
    n_matches: 32
    noise_sigma: 0.01
    max_angle_deg: 180.0
algo: ppo
head:
  kind: gpp_tangent
ppo:
  learning_rate: 3.0e-4
  n_steps: 256
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  net:
    encoder: pointnet
    pointnet:
      conv_widths: [16, 32, 64]
      head_widths: [64]
      features_dim: 64
    hidden: [64, 64]
    activation: tanh
total_steps: 200000
eval_every: 20480
eval_episodes: 500
log_every: 2048
threads: 1
