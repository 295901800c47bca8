"""Build the policy head and the policy network a run config describes.

The learner's algorithm and every actor's CPU copy are built by the same
functions here, so their state dicts (and hence :class:`~services.messages.Weights`
manifests) agree by construction.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from bpp.algos import PPOPolicy, SACPolicy
from bpp.distributions.base import PolicyHead
from bpp.distributions.gaussian import DiagGaussianHead, TanhGaussianHead
from bpp.distributions.heads import HeadOptions, make_head
from bpp.distributions.pose import TRANSLATION, BinghamRotationHead, PoseHead
from bpp.distributions.tangent import TangentGaussianRotationHead
from services.config import HeadConfig, RunConfig

__all__ = ["build_head", "build_policy", "ppo_state_independent"]


def build_head(config: HeadConfig, action_space: gym.spaces.Box) -> PolicyHead:
    """The head of ``config`` for an env with ``action_space`` (a 1-D Box).

    Box kinds take their size and bounds from the space; rotation and pose
    kinds must produce actions of the space's size (ValueError otherwise).
    Pose kinds take their translation's box from the space (the workspace in
    ``next_best_pose`` mode, ``[-1, 1]^3`` in ``delta``), so that a fresh
    policy's translations lie inside it.
    """
    if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(f"policy heads need a 1-D Box action space, got {action_space}")
    dim = int(action_space.shape[0])
    if config.kind in ("gaussian", "tanh_gaussian"):
        low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
        bounded = bool(np.isfinite(low).all() and np.isfinite(high).all())
        if config.kind == "tanh_gaussian" and not bounded:
            raise ValueError("head kind 'tanh_gaussian' needs a bounded action space")
        return make_head(
            config.kind,
            action_dim=dim,
            low=low.tolist() if bounded else None,
            high=high.tolist() if bounded else None,
        )
    options: HeadOptions = {}
    if config.is_bingham:
        options = HeadOptions(
            z_max=config.z_max,
            normalizer=config.normalizer,
            rsample_grad=config.rsample_grad,
            mode_first=config.mode_first,
            align_samples=config.align_samples,
            z_bound=config.z_bound,
            frame=config.frame,
            frame_offset=config.frame_offset,
        )
    if "pose" in config.kind:
        options["gripper"] = config.gripper
        t_low, t_high = action_space.low[TRANSLATION], action_space.high[TRANSLATION]
        if not (np.isfinite(t_low).all() and np.isfinite(t_high).all()):
            raise ValueError(
                f"pose head kind {config.kind!r} needs a bounded translation in the action "
                f"space, got low={t_low.tolist()} high={t_high.tolist()}"
            )
        options["translation_low"] = t_low.astype(np.float64).tolist()
        options["translation_high"] = t_high.astype(np.float64).tolist()
    return make_head(config.kind, action_dim=dim, **options)


def ppo_state_independent(head: PolicyHead, bingham_z: bool = False) -> list[int]:
    """Indices of the parameters PPO learns as state-independent constants in ``head``'s vector.

    These are the Gaussian log-stds (SB3's ``log_std`` parameter; the tangent
    head's are its last three). A Bingham head's 19 numbers all depend on the
    state, as in the paper, unless ``bingham_z`` (``ppo.state_independent_z``):
    then the three that give z (``v[0:3]``) are constants too, the Bingham's
    analogue of SB3's log-std. Pose heads combine their parts' indices at the
    parts' offsets (rotation, translation, gripper, in parameter order).
    """
    if isinstance(head, DiagGaussianHead | TanhGaussianHead):
        return list(range(head.action_dim, 2 * head.action_dim))
    if isinstance(head, BinghamRotationHead):
        return [0, 1, 2] if bingham_z else []
    if isinstance(head, TangentGaussianRotationHead):
        return [3, 4, 5]
    if isinstance(head, PoseHead):
        out: list[int] = []
        offset = 0
        parts = [head.rotation, head.translation]
        if head.gripper is not None:
            parts.append(head.gripper)
        for part in parts:
            out += [offset + i for i in ppo_state_independent(part, bingham_z)]
            offset += part.n_params
        return out
    raise ValueError(f"no PPO parameter layout known for head {type(head).__name__}")


def build_policy(
    config: RunConfig, obs_shape: Sequence[int], head: PolicyHead
) -> SACPolicy | PPOPolicy:
    """The module actors run: :class:`SACPolicy` or :class:`PPOPolicy` for ``config.algo``.

    Parameters are initialised from torch's global generator; an actor's copy
    is overwritten by the learner's weights before it acts.
    """
    if config.algo == "sac":
        return SACPolicy(obs_shape, head, config.sac.net)
    ppo = config.ppo
    return PPOPolicy(
        obs_shape,
        head,
        ppo.net,
        ppo_state_independent(head, ppo.state_independent_z),
        ppo.ortho_init,
        ppo.log_std_init,
    )
