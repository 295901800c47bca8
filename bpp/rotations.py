"""Unit-quaternion utilities.

Convention (docs/design.md): quaternions are ``(w, x, y, z)``, scalar first, as in
SAPIEN and ManiSkill. ``q`` and ``-q`` are the same rotation; where a sign must
be chosen, :func:`canonicalize` picks ``w >= 0``. All functions take tensors of
shape ``(..., 4)`` (or ``(..., 3)`` / ``(..., 3, 3)`` where noted) and
broadcast over the leading dimensions.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "axis_angle_to_quat",
    "canonicalize",
    "chordal_distance",
    "geodesic_angle",
    "matrix_to_quat",
    "quat_conjugate",
    "quat_multiply",
    "quat_normalize",
    "quat_to_axis_angle",
    "quat_to_matrix",
    "random_quaternion",
]


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """``q / |q|``. Raises ``ValueError`` if any norm is below ``eps`` or not finite."""
    norm = q.norm(dim=-1, keepdim=True)
    if not bool(torch.isfinite(norm).all()) or bool((norm < eps).any()):
        raise ValueError("quaternion has zero or non-finite norm; cannot normalise")
    return q / norm


def canonicalize(q: Tensor) -> Tensor:
    """Pick the representative with ``w >= 0`` (q and -q are the same rotation)."""
    sign = torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)
    return q * sign


def quat_conjugate(q: Tensor) -> Tensor:
    """The inverse rotation of a unit quaternion: ``(w, -x, -y, -z)``."""
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrix ``R(q)`` of shape ``(..., 3, 3)`` for unit ``q``."""
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(R: Tensor) -> Tensor:
    """Unit quaternion (``w >= 0``) of a rotation matrix ``(..., 3, 3)``.

    Uses the eigenvector of Bar-Itzhack's symmetric 4x4 matrix, which is exact
    for rotations and gives the nearest rotation's quaternion for slightly
    non-orthogonal input (no branch on the trace).
    """
    m = R
    K = torch.stack(
        [
            m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
            m[..., 2, 1] - m[..., 1, 2],
            m[..., 0, 2] - m[..., 2, 0],
            m[..., 1, 0] - m[..., 0, 1],
            m[..., 2, 1] - m[..., 1, 2],
            m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            m[..., 0, 1] + m[..., 1, 0],
            m[..., 0, 2] + m[..., 2, 0],
            m[..., 0, 2] - m[..., 2, 0],
            m[..., 0, 1] + m[..., 1, 0],
            m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2],
            m[..., 1, 2] + m[..., 2, 1],
            m[..., 1, 0] - m[..., 0, 1],
            m[..., 0, 2] + m[..., 2, 0],
            m[..., 1, 2] + m[..., 2, 1],
            m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1],
        ],
        dim=-1,
    ).reshape(*R.shape[:-2], 4, 4)
    _, vecs = torch.linalg.eigh(K / 3.0)
    return canonicalize(vecs[..., :, -1])


def axis_angle_to_quat(rotvec: Tensor) -> Tensor:
    """Quaternion of a rotation vector ``angle * axis`` of shape ``(..., 3)``."""
    angle = rotvec.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(half)/angle -> 1/2 as angle -> 0; the series keeps small angles exact.
    small = angle < 1e-6
    safe = torch.where(small, torch.ones_like(angle), angle)
    scale = torch.where(small, 0.5 - angle**2 / 48.0, torch.sin(half) / safe)
    return torch.cat([torch.cos(half), rotvec * scale], dim=-1)


def quat_to_axis_angle(q: Tensor) -> Tensor:
    """Rotation vector (angle in ``[0, pi]`` times axis) of unit ``q``; sign-invariant."""
    q = canonicalize(q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    small = s < 1e-6
    safe = torch.where(small, torch.ones_like(s), s)
    scale = torch.where(small, 2.0 / q[..., :1].clamp_min(1e-12), angle / safe)
    return v * scale


def chordal_distance(q: Tensor, q_ref: Tensor) -> Tensor:
    """``||R(q) - R(q_ref)||_F^2 = 8 (1 - (q . q_ref)^2)``, in ``[0, 8]``, sign-invariant."""
    dot = (q * q_ref).sum(dim=-1)
    return (8.0 * (1.0 - dot * dot)).clamp_min(0.0)


def geodesic_angle(q: Tensor, q_ref: Tensor) -> Tensor:
    """Rotation angle of ``q_ref^-1 q`` in radians, in ``[0, pi]``."""
    dot = (q * q_ref).sum(dim=-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(dot)


def random_quaternion(
    *shape: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Uniform random unit quaternions (Haar measure on SO(3)), shape ``(*shape, 4)``."""
    g = torch.randn(*shape, 4, generator=generator, dtype=dtype)
    return g / g.norm(dim=-1, keepdim=True)
