"""What an update did to a policy, and where a policy's parameters sit: numbers for the logs.

:func:`update_drift` compares one batch of distributions before and after an
update (PPO logs it per rollout): the exact ``KL(before || after)`` where a
closed form exists, for a Bingham also the part of it that the frame's turn
alone makes, and the angle by which the rotation's mode turned.
:func:`policy_diagnostics` reports a Bingham policy's largest dispersion and
how many of its states sit at the cap ``z_max`` (SAC logs it per update).
Neither draws random numbers, so logging them changes no run.

The KL of a squashed or exponential-mapped Gaussian is its base Gaussian's:
the maps are bijections, and KL does not change under a bijection.
"""

from __future__ import annotations

import torch
from torch import Tensor

from bpp.distributions.base import ActionDistribution, PolicyHead
from bpp.distributions.bingham import bingham_kl
from bpp.distributions.gaussian import (
    DiagGaussian,
    GPPRotationHead,
    TanhDiagGaussian,
    TanhGPPRotationHead,
)
from bpp.distributions.pose import (
    QUATERNION,
    BinghamRotation,
    BinghamRotationHead,
    PoseDistribution,
    PoseHead,
)
from bpp.distributions.tangent import TangentGaussianRotation, TangentGaussianRotationHead
from bpp.rotations import geodesic_angle

__all__ = ["diagnostic_names", "policy_diagnostics", "rotation_slot", "update_drift"]

#: The per-update numbers :func:`policy_diagnostics` gives for a Bingham rotation.
_BINGHAM_DIAGNOSTICS = ("z1_mean", "z_capped_fraction")


def rotation_slot(head: PolicyHead) -> slice | None:
    """Where ``head``'s actions hold a (raw or unit) quaternion, or None if they do not."""
    if isinstance(
        head,
        BinghamRotationHead | GPPRotationHead | TanhGPPRotationHead | TangentGaussianRotationHead,
    ):
        return slice(0, 4)
    if isinstance(head, PoseHead):
        return QUATERNION
    return None


def _gaussian_kl(mean_p: Tensor, std_p: Tensor, mean_q: Tensor, std_q: Tensor) -> Tensor:
    var_ratio = (std_p / std_q).square()
    white = ((mean_p - mean_q) / std_q).square()
    return 0.5 * (var_ratio + white - 1.0 - var_ratio.log()).sum(-1)


def _kl(
    before: ActionDistribution, after: ActionDistribution
) -> tuple[Tensor | None, Tensor | None]:
    """``(exact KL, its frame part)`` per row; None where no closed form is known here."""
    if isinstance(before, PoseDistribution) and isinstance(after, PoseDistribution):
        parts = [(before.rotation, after.rotation), (before.translation, after.translation)]
        if before.gripper is not None and after.gripper is not None:
            parts.append((before.gripper, after.gripper))
        kls = [_kl(p, q) for p, q in parts]
        exact = [kl for kl, _ in kls if kl is not None]
        if len(exact) < len(kls):
            return None, None
        return torch.stack(exact).sum(0), kls[0][1]
    if isinstance(before, BinghamRotation) and isinstance(after, BinghamRotation):
        p, q = before.bingham, after.bingham
        return bingham_kl(p, q), bingham_kl(p, q, frame_only=True)
    for kind in (DiagGaussian, TangentGaussianRotation):
        if isinstance(before, kind) and isinstance(after, kind):
            return _gaussian_kl(before.mean, before.std, after.mean, after.std), None
    if isinstance(before, TanhDiagGaussian) and isinstance(after, TanhDiagGaussian):
        base_p, base_q = before.base, after.base
        return _gaussian_kl(base_p.mean, base_p.std, base_q.mean, base_q.std), None
    return None, None


@torch.no_grad()
def update_drift(
    head: PolicyHead, before: ActionDistribution, after: ActionDistribution
) -> dict[str, Tensor]:
    """Per-row ``(B,)`` numbers of how ``after`` differs from ``before`` (same states).

    Keys, where they apply: ``kl`` (exact ``KL(before || after)``), ``kl_frame``
    (a Bingham's: the KL of turning the frame alone, z held at its old value;
    see :func:`~bpp.distributions.bingham.bingham_kl`), ``mode_turn_deg`` (the
    angle between the rotation parts' modes, a raw 4-vector's normalised).
    """
    out: dict[str, Tensor] = {}
    kl, kl_frame = _kl(before, after)
    if kl is not None:
        out["kl"] = kl
    if kl_frame is not None:
        out["kl_frame"] = kl_frame
    slot = rotation_slot(head)
    if slot is not None:
        a, b = before.mode[..., slot], after.mode[..., slot]
        a = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        b = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        out["mode_turn_deg"] = torch.rad2deg(geodesic_angle(a, b))
    return out


def _bingham_head(head: PolicyHead) -> BinghamRotationHead | None:
    rotation = head.rotation if isinstance(head, PoseHead) else head
    return rotation if isinstance(rotation, BinghamRotationHead) else None


def diagnostic_names(head: PolicyHead) -> tuple[str, ...]:
    """The keys :func:`policy_diagnostics` returns for ``head``'s distributions, in order."""
    return _BINGHAM_DIAGNOSTICS if _bingham_head(head) is not None else ()


@torch.no_grad()
def policy_diagnostics(head: PolicyHead, dist: ActionDistribution) -> dict[str, Tensor]:
    """Scalars over the batch of ``dist`` (built by ``head``), keys :func:`diagnostic_names`.

    For a Bingham rotation: ``z1_mean``, the mean of the most negative
    dispersion, and ``z_capped_fraction``, the share of rows whose ``z1`` is
    within 1e-4 (relative) of ``-z_max``. Empty for other heads.
    """
    bingham_head = _bingham_head(head)
    rotation = dist.rotation if isinstance(dist, PoseDistribution) else dist
    if bingham_head is None or not isinstance(rotation, BinghamRotation):
        return {}
    z1 = rotation.bingham.z[..., 0].detach()
    capped = (z1 <= -bingham_head.z_max * (1.0 - 1e-4)).to(z1.dtype)
    return {"z1_mean": z1.mean(), "z_capped_fraction": capped.mean()}
