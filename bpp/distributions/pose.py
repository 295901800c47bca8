"""Rotation and pose policy heads with one interface for SAC and PPO.

Action layout (shared with ``envs/``; see :data:`TRANSLATION`, :data:`QUATERNION`,
:data:`GRIPPER`)::

    action[..., 0:3]  translation
    action[..., 3:7]  rotation as a quaternion (w, x, y, z)
    action[..., 7]    gripper (absent when the head is built with gripper=False)

For BPP the quaternion slot holds a unit quaternion drawn from a Bingham
distribution; for GPP it holds the raw 4-vector that the environment
normalises (see :mod:`bpp.distributions.gaussian`).

Raw parameter layout, in docs/design.md's order (rotation, translation, gripper)::

    BPP pose: params[0:19] Bingham 19-vector | [19:25] translation mean, log_std | [25:27] gripper
    GPP pose: params[0:8]  Gaussian 4-vector | [8:14]  translation mean, log_std | [14:16] gripper

**Parameter counts.** BPP pose has 19 + 6 + 2 = 27 outputs, as docs/design.md says.
docs/design.md also says the GPP pose policy has 14, but 14 = 8 + 6 is the GPP
pose *without* a gripper: with the same Gaussian gripper (2) as BPP it has
8 + 6 + 2 = 16. We use 16 by default, because the two pose heads must differ
only in the rotation part for the ablation to be fair. ``gripper=False`` gives
the 14 (and 25) of a gripper-free pose task.

**Independence.** The joint density is the product of the parts', so
``log_prob`` and ``entropy`` are the sums of the parts' values, and SAC's
default target entropy is the sum of the parts' targets.

**BPP's target entropy.** SB3's heuristic target ``-d`` on the unit box
``[-1, 1]^d`` sits ``1 + log 2`` nats per degree of freedom below that box's
maximum entropy (the uniform's, ``d log 2``). We transport that rule to S^3,
whose maximum is the uniform's ``log(2 pi^2) ~ 2.98`` over 3 degrees of
freedom: ``H* = log(2 pi^2) - 3 (1 + log 2) = log(pi^2 / 4) - 3 ~ -2.097``.
The same rule gives SB3's ``-d`` back for a box, so BPP and GPP heads are
asked for the same concentration relative to their action spaces. The
isotropic Bingham ``z = (-c, -c, -c)`` with this entropy has ``c ~ 55.9``, about
an 11 degree standard deviation of the rotation angle about each axis
(tests/test_pose.py checks the entropy at that ``c``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from torch import Tensor

from bpp.distributions.base import ActionDistribution, PolicyHead
from bpp.distributions.bingham import FRAMES, Z_BOUNDS, Bingham
from bpp.distributions.gaussian import (
    DiagGaussianHead,
    GPPRotationHead,
    TanhGaussianHead,
    TanhGPPRotationHead,
)
from bpp.distributions.tangent import TangentGaussianRotationHead

__all__ = [
    "BINGHAM_PARAMS",
    "GRIPPER",
    "POSE_ACTION_DIM",
    "QUATERNION",
    "RSAMPLE_GRADS",
    "TRANSLATION",
    "BPPPoseHead",
    "BinghamRotation",
    "BinghamRotationHead",
    "GPPPoseHead",
    "GPPTangentPoseHead",
    "PoseDistribution",
    "PoseHead",
    "bingham_target_entropy",
]

#: Action slices of a pose action (docs/design.md's layout, shared with the envs).
TRANSLATION = slice(0, 3)
QUATERNION = slice(3, 7)
GRIPPER = slice(7, 8)
#: Pose action size with a gripper (7 without).
POSE_ACTION_DIM = 8
#: Size of the paper's Bingham parameter vector.
BINGHAM_PARAMS = 19
#: The Bingham heads' estimators of the rsample gradient in z (see :class:`BinghamRotation`).
RSAMPLE_GRADS = ("unbiased", "pathwise")
RsampleGrad = Literal["unbiased", "pathwise"]


def bingham_target_entropy() -> float:
    """SAC's default target entropy on S^3: ``log(2 pi^2) - 3 (1 + log 2) ~ -2.097``.

    See the module docstring for the derivation from SB3's ``-d`` heuristic.
    """
    return math.log(2.0 * math.pi**2) - 3.0 * (1.0 + math.log(2.0))


class BinghamRotation(ActionDistribution):
    """A batch of Bingham distributions as rotation actions ``(..., 4)``.

    ``log_prob(q) == log_prob(-q)``, and the environment treats ``q`` and ``-q``
    as the same rotation. The Bingham sampler returns either sign with
    probability 1/2; with ``align_samples=True`` (the default) each sample is
    flipped into its mode's hemisphere (``q . mode >= 0``): the same rotation
    and the same density, but a critic ``Q(s, q)`` then sees one sign per
    rotation near the policy, as it does for a Gaussian's raw 4-vector, and
    need not learn that ``Q(s, q) = Q(s, -q)`` from data.

    ``rsample_grad`` picks the gradient in the dispersions:
    ``"unbiased"`` (default) returns the score of
    :meth:`Bingham.rsample_with_score` from :meth:`rsample_with_log_prob_and_score`,
    ``"pathwise"`` a zero score, which leaves the proposal's pathwise
    gradient alone (the original paper's estimator; biased).
    """

    def __init__(
        self, bingham: Bingham, rsample_grad: RsampleGrad = "unbiased", align_samples: bool = True
    ) -> None:
        _check_rsample_grad(rsample_grad)
        self.bingham = bingham
        self.rsample_grad = rsample_grad
        self.align_samples = bool(align_samples)

    def _aligned(self, x: Tensor) -> Tensor:
        if not self.align_samples:
            return x
        flip = (x * self.bingham.mode).sum(-1, keepdim=True) < 0
        return torch.where(flip, -x, x)

    def sample(self) -> Tensor:
        return self._aligned(self.bingham.sample())

    def rsample(self) -> Tensor:
        return self._aligned(self.bingham.rsample())

    def rsample_with_log_prob_and_score(self) -> tuple[Tensor, Tensor, Tensor]:
        if self.rsample_grad == "pathwise":
            return super().rsample_with_log_prob_and_score()
        action, score = self.bingham.rsample_with_score()
        action = self._aligned(action)
        return action, self.log_prob(action), score

    def log_prob(self, action: Tensor) -> Tensor:
        if action.shape[-1:] != (4,):
            raise ValueError(
                f"a rotation action is a (..., 4) quaternion, got shape {tuple(action.shape)}"
            )
        return self.bingham.log_prob(action)

    def entropy(self) -> Tensor:
        return self.bingham.entropy()

    @property
    def mode(self) -> Tensor:
        return self.bingham.mode


def _check_rsample_grad(rsample_grad: str) -> None:
    if rsample_grad not in RSAMPLE_GRADS:
        raise ValueError(
            f"rsample_grad must be one of {', '.join(RSAMPLE_GRADS)}, got {rsample_grad!r}"
        )


class BinghamRotationHead(PolicyHead):
    """BPP for rotations: the paper's 19-vector -> :class:`BinghamRotation`.

    Args:
        z_max: cap on the dispersions' magnitude (docs/design.md; the paper's 500).
        normalizer: ``"exact"`` (default), ``"mlp"`` (a paper-style net fitted
            to log N) or ``"paper_mlp"`` (the paper's net regressing N); the
            nets are for ablations.
        rsample_grad: ``"unbiased"`` (default) or ``"pathwise"``; see
            :class:`BinghamRotation`.
        mode_first: take the mode from the first of the four Gram–Schmidt
            vectors instead of the last (the paper's order); see
            :func:`~bpp.distributions.bingham.vector_to_parameters`.
        align_samples: return samples in the mode's hemisphere (default); see
            :class:`BinghamRotation`.
        z_bound: ``"restoring"`` (default) or ``"clamp"`` (the paper's, zero
            gradient beyond the cap); frame: ``"gram_schmidt"`` (the paper's,
            default) or ``"polar"``; frame_offset: added to the frame's four
            vectors as ``offset * I`` (default 1: unit scale from the start;
            0: the paper's). See
            :func:`~bpp.distributions.bingham.vector_to_parameters`.

    The distributions are built without argument validation (and so without
    host synchronisation): their parameters are valid by construction, and
    the 19-vector's finiteness is the network's business.

    SAC target entropy: :func:`bingham_target_entropy`.
    """

    n_params = BINGHAM_PARAMS
    action_dim = 4

    def __init__(
        self,
        z_max: float = 500.0,
        normalizer: str = "exact",
        rsample_grad: RsampleGrad = "unbiased",
        mode_first: bool = False,
        align_samples: bool = True,
        z_bound: str = "restoring",
        frame: str = "gram_schmidt",
        frame_offset: float = 1.0,
    ) -> None:
        if not (isinstance(z_max, int | float) and math.isfinite(z_max) and z_max > 0):
            raise ValueError(f"z_max must be a positive finite number, got {z_max!r}")
        _check_rsample_grad(rsample_grad)
        if z_bound not in Z_BOUNDS:
            raise ValueError(f"z_bound must be one of {', '.join(Z_BOUNDS)}, got {z_bound!r}")
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {', '.join(FRAMES)}, got {frame!r}")
        if not (isinstance(frame_offset, int | float) and math.isfinite(frame_offset)):
            raise ValueError(f"frame_offset must be a finite number, got {frame_offset!r}")
        self.z_max = float(z_max)
        self.normalizer = normalizer
        self.rsample_grad = rsample_grad
        self.mode_first = bool(mode_first)
        self.align_samples = bool(align_samples)
        self.z_bound = z_bound
        self.frame = frame
        self.frame_offset = float(frame_offset)

    def distribution(self, params: Tensor) -> BinghamRotation:
        if params.dim() < 1 or params.shape[-1] != BINGHAM_PARAMS:
            raise ValueError(
                f"BinghamRotationHead expects params with last dimension {BINGHAM_PARAMS} "
                f"(the paper's 19-vector), got shape {tuple(params.shape)}"
            )
        bingham = Bingham.from_vector(
            params,
            z_max=self.z_max,
            validate_args=False,
            normalizer=self.normalizer,
            mode_first=self.mode_first,
            z_bound=self.z_bound,
            frame=self.frame,
            frame_offset=self.frame_offset,
        )
        return BinghamRotation(bingham, self.rsample_grad, self.align_samples)

    def default_target_entropy(self) -> float:
        return bingham_target_entropy()


class PoseDistribution(ActionDistribution):
    """Independent rotation, translation and (optional) gripper parts as one pose action.

    Args:
        rotation: over ``(..., 4)``, placed at :data:`QUATERNION`.
        translation: over ``(..., 3)``, placed at :data:`TRANSLATION`.
        gripper: over ``(..., 1)``, placed at :data:`GRIPPER`; or ``None``.

    ``log_prob(a) = log p_R(a[3:7]) + log p_T(a[0:3]) + log p_G(a[7:8])``; entropy likewise.
    """

    def __init__(
        self,
        rotation: ActionDistribution,
        translation: ActionDistribution,
        gripper: ActionDistribution | None = None,
    ) -> None:
        self.rotation = rotation
        self.translation = translation
        self.gripper = gripper
        self.action_dim = POSE_ACTION_DIM if gripper is not None else POSE_ACTION_DIM - 1

    def _parts(self) -> list[tuple[ActionDistribution, slice]]:
        parts = [(self.translation, TRANSLATION), (self.rotation, QUATERNION)]
        if self.gripper is not None:
            parts.append((self.gripper, GRIPPER))
        return parts

    def sample(self) -> Tensor:
        return torch.cat([d.sample() for d, _ in self._parts()], dim=-1)

    def rsample(self) -> Tensor:
        return torch.cat([d.rsample() for d, _ in self._parts()], dim=-1)

    def rsample_with_log_prob(self) -> tuple[Tensor, Tensor]:
        # Each part fuses its own pair (a squashed Gaussian never inverts tanh).
        pairs = [d.rsample_with_log_prob() for d, _ in self._parts()]
        action = torch.cat([a for a, _ in pairs], dim=-1)
        return action, torch.stack([lp for _, lp in pairs]).sum(0)

    def rsample_with_log_prob_and_score(self) -> tuple[Tensor, Tensor, Tensor]:
        # The joint density factorises, so the joint score is the sum of the parts'.
        triples = [d.rsample_with_log_prob_and_score() for d, _ in self._parts()]
        action = torch.cat([a for a, _, _ in triples], dim=-1)
        log_prob = torch.stack([lp for _, lp, _ in triples]).sum(0)
        return action, log_prob, torch.stack([s for _, _, s in triples]).sum(0)

    def log_prob(self, action: Tensor) -> Tensor:
        if action.shape[-1:] != (self.action_dim,):
            raise ValueError(
                f"a pose action has last dimension {self.action_dim} "
                f"(translation 3, quaternion 4{', gripper 1' if self.gripper else ''}), "
                f"got shape {tuple(action.shape)}"
            )
        return torch.stack([d.log_prob(action[..., s]) for d, s in self._parts()]).sum(0)

    def entropy(self) -> Tensor:
        return torch.stack([d.entropy() for d, _ in self._parts()]).sum(0)

    @property
    def mode(self) -> Tensor:
        return torch.cat([d.mode for d, _ in self._parts()], dim=-1)


class PoseHead(PolicyHead):
    """Raw ``params = concat(rotation, translation, gripper)`` -> :class:`PoseDistribution`.

    Args:
        rotation: a head with ``action_dim == 4``.
        translation: a head with ``action_dim == 3``.
        gripper: a head with ``action_dim == 1``, or ``None``.

    SAC target entropy: the sum of the parts' targets.
    """

    def __init__(
        self, rotation: PolicyHead, translation: PolicyHead, gripper: PolicyHead | None
    ) -> None:
        for name, head, dim in (("rotation", rotation, 4), ("translation", translation, 3)) + (
            (("gripper", gripper, 1),) if gripper is not None else ()
        ):
            if head.action_dim != dim:
                raise ValueError(
                    f"the {name} head must have action_dim {dim}, got {head.action_dim}"
                )
        self.rotation = rotation
        self.translation = translation
        self.gripper = gripper
        self._sizes = [rotation.n_params, translation.n_params]
        if gripper is not None:
            self._sizes.append(gripper.n_params)
        self.n_params = sum(self._sizes)
        self.action_dim = POSE_ACTION_DIM if gripper is not None else POSE_ACTION_DIM - 1

    def distribution(self, params: Tensor) -> PoseDistribution:
        if params.dim() < 1 or params.shape[-1] != self.n_params:
            raise ValueError(
                f"{type(self).__name__} expects params with last dimension {self.n_params} "
                f"(rotation {self._sizes[0]} + translation {self._sizes[1]}"
                f"{f' + gripper {self._sizes[2]}' if self.gripper is not None else ''}), "
                f"got shape {tuple(params.shape)}"
            )
        chunks = params.split(self._sizes, dim=-1)
        return PoseDistribution(
            self.rotation.distribution(chunks[0]),
            self.translation.distribution(chunks[1]),
            self.gripper.distribution(chunks[2]) if self.gripper is not None else None,
        )

    def default_target_entropy(self) -> float:
        parts = [self.rotation, self.translation]
        if self.gripper is not None:
            parts.append(self.gripper)
        return sum(h.default_target_entropy() for h in parts)


Bounds = Sequence[float] | Tensor | float


def _gaussian_part(action_dim: int, squash: bool, low: Bounds, high: Bounds) -> PolicyHead:
    """Translation or gripper head on the box ``[low, high]``: squashed onto it for SAC
    (``a = c + h tanh(u)``), affine for PPO (``a = c + h u``, not clipped: the env clips)."""
    if squash:
        return TanhGaussianHead(action_dim, low, high)
    return DiagGaussianHead(action_dim, low, high)


class BPPPoseHead(PoseHead):
    """BPP pose: Bingham rotation (19) + Gaussian translation (6) + Gaussian gripper (2) = 27.

    Args:
        squash: tanh-squash translation and gripper onto their boxes (SAC);
            ``False`` maps a plain Gaussian affinely onto them (PPO).
        gripper: include the gripper part (``False``: 25 params, 7-D actions).
        translation_low, translation_high: the translation's box, in the
            action's units (3 entries or a scalar; default ``[-1, 1]^3``, the
            ``delta`` mode's). ``next_best_pose`` actions are absolute
            positions in metres, and their box is the task's workspace: a
            head on ``[-1, 1]^3`` there would put most of its mass outside the
            workspace, where the env's clip gives every action one outcome.
            The gripper's box is always ``[-1, 1]``.
        z_max, normalizer, rsample_grad, mode_first, align_samples, z_bound,
            frame, frame_offset: as :class:`BinghamRotationHead`.

    SAC target entropy: ``bingham_target_entropy() - 3 - 1 ~ -6.10`` with a
    gripper and the unit translation box; a box of half-ranges ``h`` adds
    ``sum log h`` (:func:`~bpp.distributions.gaussian.unit_box_target_entropy`).
    """

    def __init__(
        self,
        squash: bool = False,
        gripper: bool = True,
        translation_low: Bounds = -1.0,
        translation_high: Bounds = 1.0,
        z_max: float = 500.0,
        normalizer: str = "exact",
        rsample_grad: RsampleGrad = "unbiased",
        mode_first: bool = False,
        align_samples: bool = True,
        z_bound: str = "restoring",
        frame: str = "gram_schmidt",
        frame_offset: float = 1.0,
    ) -> None:
        super().__init__(
            BinghamRotationHead(
                z_max=z_max,
                normalizer=normalizer,
                rsample_grad=rsample_grad,
                mode_first=mode_first,
                align_samples=align_samples,
                z_bound=z_bound,
                frame=frame,
                frame_offset=frame_offset,
            ),
            _gaussian_part(3, squash, translation_low, translation_high),
            _gaussian_part(1, squash, -1.0, 1.0) if gripper else None,
        )


class GPPPoseHead(PoseHead):
    """GPP pose: Gaussian 4-vector (8) + Gaussian translation (6) + Gaussian gripper (2) = 16.

    Args:
        squash: tanh-squash every part (rotation 4-vector included) for SAC.
        gripper: include the gripper part (``False``: 14 params, 7-D actions).
        translation_low, translation_high: the translation's box, as
            :class:`BPPPoseHead`'s.

    SAC target entropy: ``-4 - 3 - 1 = -8`` with a gripper and the unit
    translation box (SB3's ``-d``), plus ``sum log h`` for a box of half-ranges ``h``.
    """

    def __init__(
        self,
        squash: bool = False,
        gripper: bool = True,
        translation_low: Bounds = -1.0,
        translation_high: Bounds = 1.0,
    ) -> None:
        super().__init__(
            TanhGPPRotationHead() if squash else GPPRotationHead(),
            _gaussian_part(3, squash, translation_low, translation_high),
            _gaussian_part(1, squash, -1.0, 1.0) if gripper else None,
        )


class GPPTangentPoseHead(PoseHead):
    """Tangent-Gaussian pose: rotation vector (6) + Gaussian translation (6) + gripper (2) = 14.

    The rotation part is :class:`~bpp.distributions.tangent.TangentGaussianRotationHead`
    (already bounded, for SAC and PPO alike); the other parts are GPP's.

    Args:
        squash: tanh-squash translation and gripper (SAC), as :class:`GPPPoseHead`.
        gripper: include the gripper part (``False``: 12 params, 7-D actions).
        translation_low, translation_high: the translation's box, as
            :class:`BPPPoseHead`'s.

    SAC target entropy: ``tangent_target_entropy() - 3 - 1 ~ -4.21`` with a gripper
    and the unit translation box, plus ``sum log h`` for a box of half-ranges ``h``.
    """

    def __init__(
        self,
        squash: bool = False,
        gripper: bool = True,
        translation_low: Bounds = -1.0,
        translation_high: Bounds = 1.0,
    ) -> None:
        super().__init__(
            TangentGaussianRotationHead(),
            _gaussian_part(3, squash, translation_low, translation_high),
            _gaussian_part(1, squash, -1.0, 1.0) if gripper else None,
        )
