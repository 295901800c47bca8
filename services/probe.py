"""The policy probe: the policy's rotation distribution at one fixed observation.

At each evaluation the learner draws ``dashboard.probe_samples`` rotations
from its current policy at a *probe observation* that never changes during a
run, and publishes them with the mode, the dispersions and (Wahba) the target
rotation as a :class:`~services.messages.PolicyProbe` on
``bpp/<run>/probe/learner``. The dashboard draws them; watching the samples
close in on the target is watching the policy learn.

- **Wahba:** the probe observation is a problem drawn from its own seed
  (``SeedSequence([seed, PROBE_STREAM])``); its ``q*`` is the target.
- **ManiSkill:** the first observation of the evaluation episodes (episode 0
  of the evaluation env, always the same); no target rotation. An
  :class:`EvalTrace` reads it during the evaluation, together with the TCP
  pose before each control step of that first episode and, in
  ``next_best_pose`` mode, the pose each step commanded (the mode action's
  translation, clipped to the workspace, and its unit quaternion). Delta
  actions command no absolute pose, so their probes carry achieved poses only.

The rotation part of an action is ``action[0:4]`` on Wahba and the pose
layout's quaternion ``action[3:7]`` elsewhere. Samples come from the
prober's own ``torch.Generator`` (the global generator is forked around
them), so probing never changes what a seeded run trains on.
"""

from __future__ import annotations

from typing import Literal, cast

import numpy as np
import torch
from torch import Tensor, nn

from bpp.distributions.base import PolicyHead
from bpp.distributions.gaussian import DiagGaussian, TanhDiagGaussian
from bpp.distributions.pose import BinghamRotation, PoseDistribution
from bpp.distributions.tangent import TangentGaussianRotation
from bpp.rotations import canonicalize
from envs.factory import WAHBA
from envs.maniskill.layout import POSE_ACTION_LAYOUT
from envs.spaces import action_quaternion_slot
from envs.wahba import sample_problems, wahba_streams
from services.config import RunConfig
from services.messages import PolicyProbe
from services.rollout import EnvGroup, wahba_points

__all__ = ["PROBE_STREAM", "EvalTrace", "Prober"]

#: Tag of the probe's random streams in ``SeedSequence([seed, PROBE_STREAM])``.
PROBE_STREAM = 0x5052_4F42


def _seed(config: RunConfig, part: int) -> int:
    entropy = [config.seed, PROBE_STREAM, part]
    return int(np.random.SeedSequence(entropy).generate_state(1, np.uint32)[0])


class EvalTrace:
    """``run_episodes``' ``on_step`` observer: the first observation of an evaluation, and
    (ManiSkill) the poses of env 0's first episode (module doc)."""

    def __init__(self) -> None:
        self.first_obs: np.ndarray | None = None
        self.achieved: list[np.ndarray] = []
        self.target: list[np.ndarray] = []

    def __call__(self, group: EnvGroup, action: np.ndarray) -> None:
        if self.first_obs is None:
            self.first_obs = group.obs[:1].copy()
        env = group.envs[0]
        if group.batched or group.episode[0] != 0 or not hasattr(env, "tcp_pose_at_base"):
            return
        position, q = env.tcp_pose_at_base()
        self.achieved.append(np.array([*position, *q], dtype=np.float32))
        if env.action_mode == "next_best_pose":
            from envs.maniskill.pose_action import unit_quaternion

            a = np.asarray(action[0], dtype=np.float64)
            box = env.config
            p = np.clip(a[POSE_ACTION_LAYOUT.translation], box.workspace_low, box.workspace_high)
            q = unit_quaternion(a[POSE_ACTION_LAYOUT.quaternion])
            self.target.append(np.array([*p, *q], dtype=np.float32))

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(achieved (T, 7), target (T or 0, 7))`` float32."""
        return _stack(self.achieved), _stack(self.target)


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    return np.stack(rows) if rows else np.zeros((0, 7), dtype=np.float32)


class Prober:
    """Probes a policy of the run ``config`` at the run's probe observation (module doc).

    Args:
        config: the run config; ``dashboard.probe_samples`` samples per probe.
    """

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self.n_samples = config.dashboard.probe_samples
        self.slot = action_quaternion_slot(config.env)
        self.generator = torch.Generator().manual_seed(_seed(config, 1))
        self.obs: np.ndarray | None = None
        self.target = np.zeros((0, 4), dtype=np.float32)
        if config.env.name == WAHBA:
            problem = sample_problems(config.env.wahba, wahba_streams(_seed(config, 0)), 1)
            self.obs = wahba_points(problem.obs)
            self.target = problem.q_true.astype(np.float32)

    @torch.no_grad()
    def probe(
        self,
        policy: nn.Module,
        step: int,
        version: int,
        incarnation: int,
        trace: EvalTrace | None = None,
    ) -> PolicyProbe:
        """``n_samples`` rotations of ``policy`` at the probe observation, with its mode and
        dispersions, and ``trace``'s poses (an evaluation's; outside Wahba its first
        observation is the probe observation, kept from the first). Raises ValueError
        without a probe observation, or for a head whose rotation part is neither a
        Bingham nor a Gaussian."""
        if self.obs is None and trace is not None:
            self.obs = trace.first_obs
        if self.obs is None:
            raise ValueError("outside Wahba the probe observation comes from an EvalTrace")
        achieved, commanded = trace.poses() if trace is not None else (_stack([]), _stack([]))
        device = next(policy.parameters()).device
        obs = torch.from_numpy(self.obs).to(device)
        out = policy(obs)
        params = (out[0] if isinstance(out, tuple) else out).detach().cpu()
        head = cast(PolicyHead, policy.head)
        family, dispersion = _dispersion(head.distribution(params), self.slot)
        mode = _unit(head.distribution(params).mode[:, self.slot])[0]
        # Sampled on the CPU from our own generator, with the global one put back after.
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.generator.get_state())
            many = head.distribution(params.expand(self.n_samples, -1)).sample()
            self.generator.set_state(torch.get_rng_state())
        return PolicyProbe(
            source="learner",
            step=int(step),
            policy_version=int(version),
            incarnation=int(incarnation),
            head=family,
            samples=_unit(many[:, self.slot]).numpy(),
            mode=mode.numpy(),
            target=self.target,
            dispersion=dispersion,
            ee_achieved=achieved.astype(np.float32),
            ee_target=commanded.astype(np.float32),
        )


def _unit(q: Tensor) -> Tensor:
    """Unit quaternions with ``w >= 0`` (the sign logs use), float32."""
    q = q.double()
    return canonicalize(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)).float()


def _dispersion(
    dist: object, slot: slice
) -> tuple[Literal["bingham", "gaussian", "tangent"], np.ndarray]:
    """``(family, dispersion)`` of the rotation part of ``dist`` (batch of one)."""
    rotation = dist.rotation if isinstance(dist, PoseDistribution) else dist
    if isinstance(rotation, BinghamRotation):
        return "bingham", rotation.bingham.z[0].float().numpy()
    if isinstance(rotation, TangentGaussianRotation):
        return "tangent", rotation.std[0].float().numpy()
    if isinstance(rotation, TanhDiagGaussian):
        rotation = rotation.base
    if isinstance(rotation, DiagGaussian):
        std = rotation.std[0]
        if std.shape[-1] != 4:  # a box head over the whole action
            std = std[slot]
        return "gaussian", std.float().numpy()
    raise ValueError(f"no rotation probe for {type(rotation).__name__}")
