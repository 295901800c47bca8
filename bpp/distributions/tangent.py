r"""A Gaussian over rotation vectors, mapped to unit quaternions: the ``gpp_tangent`` head.

The tangent-vector action of Schuck, Samy and Schoellig (*A Primer on SO(3)
Action Representations in Deep RL*): a diagonal Gaussian ``u ~ N(mean,
diag(std^2))`` in R^3, squashed radially into the open ball of radius pi,

.. math::

    r = f(|u|)\, \frac{u}{|u|}, \qquad f(\rho) = \pi \tanh(\rho / \pi),

(slope 1 at the origin, so small rotations are the Gaussian's own), and
mapped to the unit quaternion of the rotation by the angle ``|r|`` about
``r / |r|`` (the exponential map)

.. math::

    q = \exp(r) = \big(\cos(|r|/2),\ \sin(|r|/2)\, r / |r|\big),

whose scalar part is positive (``|r| < pi``): one sign per rotation. The
rotation turns vectors by the right-hand rule about ``r``: ``r = (pi/2, 0,
0)`` takes ``e_y`` to ``e_z``.

**The density.** As SB3's squashed Gaussian, :meth:`TangentGaussianRotation.log_prob`
is the density of the pre-image ``r`` of the action:

.. math::

    \log p(r) = \log \mathcal N(u; \mu, \sigma)
        - \log f'(\rho) - 2 \log \frac{f(\rho)}{\rho}, \qquad \rho = |u|,

against **Lebesgue measure on the rotation vectors** (the ball ``|r| < pi``
in R^3). It is not a density on S^3 or against the Haar measure of SO(3);
those differ from it by the exponential map's Jacobian, a function of the
action alone. ``log f'(rho) = log(1 - tanh(rho/pi)^2)`` in the stable form of
:func:`~bpp.distributions.gaussian.log_one_minus_tanh_sq`.

**SAC target entropy** by the rule of :func:`~bpp.distributions.pose.bingham_target_entropy`
(SB3's ``-d`` is ``1 + log 2`` nats per degree of freedom below the box's
maximum entropy): the ball's maximum is ``log(4 pi^4 / 3)``, so
``H* = log(4 pi^4 / 3) - 3 (1 + log 2) ~ -0.21``, an isotropic standard
deviation of about 13 degrees per axis for a concentrated policy.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import Tensor

from bpp.distributions.base import ActionDistribution, PolicyHead
from bpp.distributions.gaussian import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    log_one_minus_tanh_sq,
    split_mean_log_std,
)

__all__ = [
    "TangentGaussianRotation",
    "TangentGaussianRotationHead",
    "exp_map",
    "log_map",
    "squash_radius",
    "tangent_target_entropy",
    "unsquash_radius",
]

_LOG_2PI = math.log(2.0 * math.pi)
#: Gauss–Hermite nodes per dimension of the entropy's ``E[log |det J|]``.
_ENTROPY_NODES = 8


def tangent_target_entropy() -> float:
    """SAC's default target entropy of the tangent head: ``log(4 pi^4 / 3) - 3 (1 + log 2)``."""
    return math.log(4.0 * math.pi**4 / 3.0) - 3.0 * (1.0 + math.log(2.0))


def _tanh_ratio(x2: Tensor) -> Tensor:
    """``tanh(x) / x`` as a function of ``x^2``, smooth (and exact to rounding) at 0."""
    small = x2 < 1e-6
    safe = torch.where(small, torch.ones_like(x2), x2)
    x = safe.sqrt()
    return torch.where(small, 1.0 - x2 / 3.0, torch.tanh(x) / x)


def squash_radius(u: Tensor) -> Tensor:
    """``r = pi tanh(|u| / pi) u / |u|`` ``(..., 3)``: R^3 onto the open ball of radius pi."""
    x2 = u.square().sum(-1, keepdim=True) / math.pi**2
    return u * _tanh_ratio(x2)


def unsquash_radius(r: Tensor) -> Tensor:
    """The inverse of :func:`squash_radius`; ``|r|`` is clamped just inside ``pi``."""
    eps = torch.finfo(r.dtype).eps
    t = (r.norm(dim=-1, keepdim=True) / math.pi).clamp(max=1.0 - eps)  # tanh(|u| / pi)
    small = t < 1e-4
    safe = torch.where(small, torch.ones_like(t), t)
    # atanh(t) / t, with its series below 1e-4.
    ratio = torch.where(small, 1.0 + t.square() / 3.0, torch.atanh(safe) / safe)
    return r * ratio


def _log_sech_sq(x2: Tensor) -> Tensor:
    """``log(1 - tanh(x)^2)`` as a function of ``x^2``, smooth at 0."""
    small = x2 < 1e-6
    safe = torch.where(small, torch.ones_like(x2), x2)
    return torch.where(small, x2 * (x2 / 6.0 - 1.0), log_one_minus_tanh_sq(safe.sqrt()))


def _log_abs_det_squash(u: Tensor) -> Tensor:
    """``log |det d r / d u| = log f'(rho) + 2 log(f(rho) / rho)``, shape ``(...,)``."""
    x2 = u.square().sum(-1) / math.pi**2
    return _log_sech_sq(x2) + 2.0 * torch.log(_tanh_ratio(x2))


def exp_map(r: Tensor) -> Tensor:
    """Unit quaternion ``(w, x, y, z)`` of the rotation vector ``r`` ``(..., 3)``.

    ``(cos(|r|/2), sin(|r|/2) r / |r|)``, smooth at ``r = 0``; ``w > 0`` for ``|r| < pi``.
    """
    t2 = r.square().sum(-1, keepdim=True)  # |r|^2
    small = t2 < 1e-8
    safe = torch.where(small, torch.ones_like(t2), t2)
    t = safe.sqrt()
    # sin(t/2) / t -> 1/2 - t^2/48 near 0.
    scale = torch.where(small, 0.5 - t2 / 48.0, torch.sin(0.5 * t) / t)
    cos = torch.where(small, 1.0 - t2 / 8.0, torch.cos(0.5 * t))
    return torch.cat([cos, r * scale], dim=-1)


def log_map(q: Tensor) -> Tensor:
    """Rotation vector ``(..., 3)`` with ``|r| <= pi`` of unit quaternions ``q`` (either sign)."""
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, q[..., :1])
    small = s < 1e-7
    safe = torch.where(small, torch.ones_like(s), s)
    scale = torch.where(small, 2.0 / q[..., :1].clamp_min(1e-12), angle / safe)
    return v * scale


@functools.lru_cache(maxsize=8)
def _hermite_3d(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """A product Gauss–Hermite rule for ``E[f(N(0, I_3))]``: nodes ``(K, 3)``, weights ``(K,)``."""
    x, w = np.polynomial.hermite.hermgauss(_ENTROPY_NODES)
    x, w = x * math.sqrt(2.0), w / math.sqrt(math.pi)
    grid = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)
    weights = np.einsum("i,j,k->ijk", w, w, w).reshape(-1)
    return (
        torch.as_tensor(grid, dtype=dtype, device=device),
        torch.as_tensor(weights, dtype=dtype, device=device),
    )


class TangentGaussianRotation(ActionDistribution):
    """``q = exp(squash_radius(u))``, ``u ~ N(mean, diag(exp(log_std)^2))`` (module docstring).

    Args:
        mean: ``(..., 3)``.
        log_std: ``(..., 3)``, clamped to SB3's ``[LOG_STD_MIN, LOG_STD_MAX]``.

    Actions are unit quaternions ``(..., 4)`` with ``w >= 0``. ``log_prob`` of
    a given action inverts both maps (``q`` and ``-q`` give the same value);
    near ``|r| = pi`` float32 cannot resolve the pre-image (as ``atanh``
    near 1 for SB3's squashed Gaussian), so SAC uses
    :meth:`rsample_with_log_prob`, which never inverts. The mode is the
    image of the mean, ``exp(squash_radius(mean))``, as SB3's squashed mode
    is ``tanh(mean)``. ``entropy`` is ``H[N] + E[log |det J|]``, the
    expectation by an 8^3-node Gauss–Hermite rule.
    """

    def __init__(self, mean: Tensor, log_std: Tensor) -> None:
        if mean.shape[-1:] != (3,) or mean.shape != log_std.shape:
            raise ValueError(
                f"mean and log_std must both be (..., 3), got {tuple(mean.shape)} "
                f"and {tuple(log_std.shape)}"
            )
        self.mean = mean
        self.log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        self.std = self.log_std.exp()

    def _log_prob_pre_image(self, u: Tensor, white: Tensor) -> Tensor:
        gauss = (-0.5 * white.square() - self.log_std).sum(-1) - 1.5 * _LOG_2PI
        return gauss - _log_abs_det_squash(u)

    def sample(self) -> Tensor:
        with torch.no_grad():
            return self.rsample()

    def rsample(self) -> Tensor:
        u = self.mean + self.std * torch.randn_like(self.mean)
        return exp_map(squash_radius(u))

    def rsample_with_log_prob(self) -> tuple[Tensor, Tensor]:
        eps = torch.randn_like(self.mean)
        u = torch.addcmul(self.mean, self.std, eps)
        return exp_map(squash_radius(u)), self._log_prob_pre_image(u, eps)

    def log_prob(self, action: Tensor) -> Tensor:
        if action.shape[-1:] != (4,):
            raise ValueError(
                f"a rotation action is a (..., 4) quaternion, got shape {tuple(action.shape)}"
            )
        u = unsquash_radius(log_map(action))
        return self._log_prob_pre_image(u, (u - self.mean) / self.std)

    def entropy(self) -> Tensor:
        nodes, weights = _hermite_3d(self.mean.dtype, self.mean.device)
        u = self.mean.unsqueeze(-2) + self.std.unsqueeze(-2) * nodes  # (..., K, 3)
        expected_log_det = (_log_abs_det_squash(u) * weights).sum(-1)
        gauss = (0.5 * (1.0 + _LOG_2PI) + self.log_std).sum(-1)
        return gauss + expected_log_det

    @property
    def mode(self) -> Tensor:
        return exp_map(squash_radius(self.mean))


class TangentGaussianRotationHead(PolicyHead):
    """``gpp_tangent``: 6 raw outputs ``concat(mean, log_std)`` -> :class:`TangentGaussianRotation`.

    One head for SAC and PPO: the squash is part of the distribution, so PPO's
    ratio and SAC's log-likelihood see the same density. PPO learns the
    log-stds as state-independent constants (SB3's ``log_std``), indices 3-5.

    SAC target entropy: :func:`tangent_target_entropy`.
    """

    n_params = 6
    action_dim = 4

    def distribution(self, params: Tensor) -> TangentGaussianRotation:
        mean, log_std = split_mean_log_std(params, 3, type(self).__name__)
        return TangentGaussianRotation(mean, log_std)

    def default_target_entropy(self) -> float:
        return tangent_target_entropy()
