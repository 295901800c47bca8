"""Learner-side reinforcement-learning algorithms: SAC and PPO with pluggable policy heads."""

from bpp.algos.buffers import ReplayBuffer, RolloutBuffer, compute_gae
from bpp.algos.ppo import PPO, PPOConfig, PPOPolicy
from bpp.algos.rate_limiter import RateLimiter
from bpp.algos.sac import SAC, EnsembleCritic, SACConfig, SACPolicy

__all__ = [
    "PPO",
    "SAC",
    "EnsembleCritic",
    "PPOConfig",
    "PPOPolicy",
    "RateLimiter",
    "ReplayBuffer",
    "RolloutBuffer",
    "SACConfig",
    "SACPolicy",
    "compute_gae",
]
