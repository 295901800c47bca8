"""``make_head(kind, ...)``: build any policy head by name, for configs.

=========================  ========  ==========  ================================================
kind                       n_params  action_dim  what
=========================  ========  ==========  ================================================
``bpp_rotation``           19        4           Bingham over unit quaternions (BPP)
``gpp_rotation``           8         4           Gaussian raw 4-vector (GPP, PPO)
``gpp_rotation_tanh``      8         4           squashed Gaussian raw 4-vector (GPP, SAC)
``bpp_pose``               27        8           BPP rotation + Gaussian translation, gripper
``bpp_pose_tanh``          27        8           the same with tanh-squashed Gaussians (SAC)
``gpp_pose``               16        8           GPP rotation + Gaussian translation, gripper
``gpp_pose_tanh``          16        8           all parts tanh-squashed (SAC)
``gpp_tangent``            6         4           Gaussian rotation vector, exp-mapped (SAC, PPO)
``gpp_tangent_pose``       14        8           tangent rotation + Gaussian translation, gripper
``gpp_tangent_pose_tanh``  14        8           the same with tanh-squashed translation (SAC)
``gaussian``               2 d       d           diagonal Gaussian, optional affine bounds
``tanh_gaussian``          2 d       d           squashed Gaussian on ``[low, high]`` (SAC)
=========================  ========  ==========  ================================================

Pose kinds with ``gripper=False`` have 25 (BPP), 14 (GPP) or 12 (tangent)
params and 7-D actions; :mod:`bpp.distributions.pose` explains the counts and
the layouts, :mod:`bpp.distributions.tangent` the tangent head. Their
translation lives in ``[translation_low, translation_high]`` (default
``[-1, 1]^3``; ``next_best_pose`` tasks pass their workspace), their gripper in
``[-1, 1]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypedDict

from torch import Tensor

from bpp.distributions.base import PolicyHead
from bpp.distributions.gaussian import (
    DiagGaussianHead,
    GPPRotationHead,
    TanhGaussianHead,
    TanhGPPRotationHead,
)
from bpp.distributions.pose import (
    QUATERNION,
    BinghamRotationHead,
    Bounds,
    BPPPoseHead,
    GPPPoseHead,
    GPPTangentPoseHead,
    RsampleGrad,
)
from bpp.distributions.tangent import TangentGaussianRotationHead

__all__ = [
    "BINGHAM_DEFAULTS",
    "BOX_KINDS",
    "HEAD_KINDS",
    "POSE_KINDS",
    "ROTATION_KINDS",
    "HeadOptions",
    "make_head",
    "quaternion_slot",
]

#: The Bingham options' defaults: the paper's, except the cap on z and the frame's offset
#: (the paired grid of docs/results/README.md; docs/design.md, "The cap on z", "The frame map").
BINGHAM_DEFAULTS = {
    "z_max": 500.0,
    "normalizer": "exact",
    "rsample_grad": "unbiased",
    "mode_first": False,
    "align_samples": True,
    "z_bound": "restoring",
    "frame": "gram_schmidt",
    "frame_offset": 1.0,
}

#: Every kind :func:`make_head` accepts.
HEAD_KINDS = (
    "bpp_rotation",
    "gpp_rotation",
    "gpp_rotation_tanh",
    "bpp_pose",
    "bpp_pose_tanh",
    "gpp_pose",
    "gpp_pose_tanh",
    "gpp_tangent",
    "gpp_tangent_pose",
    "gpp_tangent_pose_tanh",
    "gaussian",
    "tanh_gaussian",
)

_BINGHAM_KINDS = ("bpp_rotation", "bpp_pose", "bpp_pose_tanh")
#: Kinds whose whole action is a rotation's quaternion, ``action[0:4]``.
ROTATION_KINDS = ("bpp_rotation", "gpp_rotation", "gpp_rotation_tanh", "gpp_tangent")
#: Kinds of an 8-D pose action, the quaternion at :data:`~bpp.distributions.pose.QUATERNION`.
POSE_KINDS = (
    "bpp_pose",
    "bpp_pose_tanh",
    "gpp_pose",
    "gpp_pose_tanh",
    "gpp_tangent_pose",
    "gpp_tangent_pose_tanh",
)
#: Kinds of a plain bounded (or unbounded) box action, with no rotation in it.
BOX_KINDS = ("gaussian", "tanh_gaussian")
_ROTATION_SLOT = slice(0, 4)


def quaternion_slot(kind: str) -> slice | None:
    """Where the actions of a head of ``kind`` hold the rotation's quaternion (a raw
    4-vector or a unit quaternion): ``[0:4]`` for the rotation kinds, the pose layout's
    :data:`~bpp.distributions.pose.QUATERNION` for the pose kinds, None for the box kinds.

    The one answer to that question: configs, actors, the learner and the probe ask it.
    """
    if kind not in HEAD_KINDS:
        raise ValueError(f"unknown head kind {kind!r}; allowed kinds: {', '.join(HEAD_KINDS)}")
    if kind in ROTATION_KINDS:
        return _ROTATION_SLOT
    return QUATERNION if kind in POSE_KINDS else None


class _BinghamOptions(TypedDict):
    z_max: float
    normalizer: str
    rsample_grad: RsampleGrad
    mode_first: bool
    align_samples: bool
    z_bound: str
    frame: str
    frame_offset: float


class _TranslationBox(TypedDict, total=False):
    translation_low: Bounds
    translation_high: Bounds


class HeadOptions(_TranslationBox, total=False):
    """:func:`make_head`'s keyword options but ``action_dim``, for callers that pick some."""

    low: Bounds | None
    high: Bounds | None
    gripper: bool
    z_max: float
    normalizer: str
    rsample_grad: RsampleGrad
    mode_first: bool
    align_samples: bool
    z_bound: str
    frame: str
    frame_offset: float


def make_head(
    kind: str,
    *,
    action_dim: int | None = None,
    low: Sequence[float] | Tensor | float | None = None,
    high: Sequence[float] | Tensor | float | None = None,
    gripper: bool = True,
    translation_low: Sequence[float] | Tensor | float | None = None,
    translation_high: Sequence[float] | Tensor | float | None = None,
    z_max: float = 500.0,
    normalizer: str = "exact",
    rsample_grad: RsampleGrad = "unbiased",
    mode_first: bool = False,
    align_samples: bool = True,
    z_bound: str = "restoring",
    frame: str = "gram_schmidt",
    frame_offset: float = 1.0,
) -> PolicyHead:
    """Build the policy head called ``kind`` (see the module table).

    Args:
        kind: one of :data:`HEAD_KINDS`.
        action_dim: required for ``gaussian`` and ``tanh_gaussian``; for the
            other kinds it may be given as a check against the head's own size.
        low, high: action bounds, only for ``gaussian`` (optional) and
            ``tanh_gaussian`` (required).
        gripper: pose kinds only: include the gripper part.
        translation_low, translation_high: pose kinds only: the translation's
            box (both or neither; default ``[-1, 1]^3``).
        z_max, normalizer, rsample_grad, mode_first, align_samples, z_bound, frame,
            frame_offset: Bingham kinds only (see :class:`BinghamRotationHead`).

    Raises:
        ValueError: an unknown kind (the message lists the allowed ones), an
            option the kind does not take, or an ``action_dim`` that disagrees.
    """
    if kind not in HEAD_KINDS:
        raise ValueError(f"unknown head kind {kind!r}; allowed kinds: {', '.join(HEAD_KINDS)}")
    if kind not in BOX_KINDS and (low is not None or high is not None):
        raise ValueError(
            f"head kind {kind!r} takes no action bounds; rotation heads define their own "
            "and pose kinds take translation_low and translation_high"
        )
    if kind not in POSE_KINDS and not gripper:
        raise ValueError(f"gripper=False only applies to pose kinds, not {kind!r}")
    if (translation_low is None) != (translation_high is None):
        raise ValueError("give both translation_low and translation_high, or neither")
    if kind not in POSE_KINDS and translation_low is not None:
        raise ValueError(f"translation bounds only apply to pose kinds, not {kind!r}")
    box: _TranslationBox = {}
    if translation_low is not None and translation_high is not None:
        box = {"translation_low": translation_low, "translation_high": translation_high}
    bingham_options: _BinghamOptions = {
        "z_max": z_max,
        "normalizer": normalizer,
        "rsample_grad": rsample_grad,
        "mode_first": mode_first,
        "align_samples": align_samples,
        "z_bound": z_bound,
        "frame": frame,
        "frame_offset": frame_offset,
    }
    if kind not in _BINGHAM_KINDS and bingham_options != BINGHAM_DEFAULTS:
        changed = [k for k, v in bingham_options.items() if v != BINGHAM_DEFAULTS[k]]
        raise ValueError(
            f"{', '.join(changed)} only apply to Bingham kinds, not {kind!r} (Bingham "
            f"options: {', '.join(bingham_options)})"
        )

    head: PolicyHead
    if kind in BOX_KINDS:
        if action_dim is None:
            raise ValueError(f"head kind {kind!r} needs action_dim")
        if kind == "gaussian":
            head = DiagGaussianHead(action_dim, low, high)
        else:
            if low is None or high is None:
                raise ValueError("head kind 'tanh_gaussian' needs low and high action bounds")
            head = TanhGaussianHead(action_dim, low, high)
        return head

    if kind == "bpp_rotation":
        head = BinghamRotationHead(**bingham_options)
    elif kind == "gpp_rotation":
        head = GPPRotationHead()
    elif kind == "gpp_rotation_tanh":
        head = TanhGPPRotationHead()
    elif kind == "gpp_tangent":
        head = TangentGaussianRotationHead()
    elif kind in ("bpp_pose", "bpp_pose_tanh"):
        head = BPPPoseHead(
            squash=kind == "bpp_pose_tanh",
            gripper=gripper,
            **box,
            **bingham_options,
        )
    elif kind in ("gpp_tangent_pose", "gpp_tangent_pose_tanh"):
        head = GPPTangentPoseHead(
            squash=kind == "gpp_tangent_pose_tanh",
            gripper=gripper,
            **box,
        )
    else:
        head = GPPPoseHead(squash=kind == "gpp_pose_tanh", gripper=gripper, **box)
    if action_dim is not None and action_dim != head.action_dim:
        raise ValueError(
            f"head kind {kind!r} produces {head.action_dim}-D actions, but action_dim={action_dim}"
        )
    return head
