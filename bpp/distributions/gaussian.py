"""Diagonal Gaussian policy heads: the GPP baseline and ordinary ``Box`` actions.

Two distributions, each with a head that maps raw network outputs
``params = concat(mean, log_std)`` of shape ``(..., 2 d)`` to it:

* :class:`DiagGaussian` (head :class:`DiagGaussianHead`), as in SB3's
  ``DiagGaussianDistribution`` and CleanRL's PPO. With bounds ``low, high`` the
  action is the affine image ``a = c + h * u`` of ``u ~ N(mean, diag(std^2))``,
  where ``c = (high + low) / 2`` and ``h = (high - low) / 2``, so the network
  works in unit scale. Actions are *not* clipped: as in SB3 and CleanRL, the
  environment side clips, and ``log_prob`` must be given the unclipped action.
* :class:`TanhDiagGaussian` (head :class:`TanhGaussianHead`), SB3's
  ``SquashedDiagGaussianDistribution`` for SAC: ``a = c + h * tanh(u)``. By the
  change of variables,

  ``log p(a) = sum_j [ log N(u_j; mean_j, std_j) - log(1 - tanh(u_j)^2) - log h_j ]``

  with ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u))``, a form that is
  exact and finite for every ``u`` (SB3 instead adds ``1e-6`` inside the log).
  ``log_std`` is clamped to SB3's ``[-20, 2]``.

GPP for rotations (docs/design.md) is the 4-D case: :class:`GPPRotationHead` (8
params) puts a diagonal Gaussian over a raw 4-vector, and the environment
normalises that vector to a unit quaternion when it applies the action.
:class:`TanhGPPRotationHead` squashes the 4-vector into ``(-1, 1)^4`` first, for
SAC. The action is the raw vector, not the normalised quaternion, because the
density (and hence PPO's ratio and SAC's log-likelihood) lives on the raw vector.

Shapes: ``params`` is ``(..., 2 d)``, actions are ``(..., d)``, ``log_prob`` and
``entropy`` are ``(...,)``. The batch shape may be any leading shape; the
:class:`~bpp.distributions.base.ActionDistribution` interface uses ``(B,)``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor
from torch.nn.functional import softplus

from bpp.distributions.base import ActionDistribution, PolicyHead

__all__ = [
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "DiagGaussian",
    "DiagGaussianHead",
    "GPPRotationHead",
    "TanhDiagGaussian",
    "TanhGPPRotationHead",
    "TanhGaussianHead",
    "log_one_minus_tanh_sq",
    "split_mean_log_std",
    "unit_box_target_entropy",
]

#: SB3's clamp on a squashed Gaussian's log standard deviation.
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0

#: Gauss–Hermite nodes used for the squashed entropy's ``E[log(1 - tanh(u)^2)]``.
#: Measured against scipy ``quad``: error <= 0.022 nats per dimension over
#: mean in [-6, 6] and log_std in [-20, 2] (worst at log_std = 2).
_ENTROPY_HERMITE_NODES = 64

_HALF_LOG_2PI_E = 0.5 * math.log(2.0 * math.pi * math.e)


def split_mean_log_std(params: Tensor, action_dim: int, what: str) -> tuple[Tensor, Tensor]:
    """Split ``(..., 2 d)`` raw outputs into ``mean (..., d)`` and ``log_std (..., d)``.

    Raises ``ValueError`` naming ``what`` if the last dimension is not ``2 d``.
    """
    if params.dim() < 1 or params.shape[-1] != 2 * action_dim:
        raise ValueError(
            f"{what} expects params with last dimension {2 * action_dim} "
            f"(mean {action_dim} + log_std {action_dim}), got shape {tuple(params.shape)}"
        )
    return params[..., :action_dim], params[..., action_dim:]


def log_one_minus_tanh_sq(u: Tensor) -> Tensor:
    """``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u))``, finite for all ``u``."""
    return 2.0 * (math.log(2.0) - u - softplus(-2.0 * u))


@functools.lru_cache(maxsize=8)
def _hermite_rule(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Probabilists' form of the Gauss–Hermite rule: ``E[f(N(0,1))] ~ sum w_k f(x_k)``."""
    x, w = np.polynomial.hermite.hermgauss(_ENTROPY_HERMITE_NODES)
    nodes = torch.as_tensor(x * math.sqrt(2.0), dtype=dtype, device=device)
    weights = torch.as_tensor(w / math.sqrt(math.pi), dtype=dtype, device=device)
    return nodes, weights


def _bounds(
    action_dim: int,
    low: Sequence[float] | Tensor | float | None,
    high: Sequence[float] | Tensor | float | None,
) -> tuple[Tensor, Tensor] | None:
    """Validate ``low, high`` and return ``(centre, half_range)`` in float64, or None."""
    if low is None and high is None:
        return None
    if low is None or high is None:
        raise ValueError("give both low and high action bounds, or neither")
    lo = torch.as_tensor(low, dtype=torch.float64).flatten()
    hi = torch.as_tensor(high, dtype=torch.float64).flatten()
    if lo.numel() == 1:
        lo = lo.expand(action_dim)
    if hi.numel() == 1:
        hi = hi.expand(action_dim)
    if lo.shape != (action_dim,) or hi.shape != (action_dim,):
        raise ValueError(
            f"action bounds must have {action_dim} entries (or 1), "
            f"got low {tuple(lo.shape)} and high {tuple(hi.shape)}"
        )
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise ValueError("action bounds must be finite")
    if not bool((hi > lo).all()):
        raise ValueError(f"action bounds need low < high everywhere, got low={lo}, high={hi}")
    return (hi + lo) / 2.0, (hi - lo) / 2.0


def unit_box_target_entropy(action_dim: int, bounds: tuple[Tensor, Tensor] | None) -> float:
    """SB3's SAC target entropy ``-d``, moved from the unit box to the action box.

    SB3 rescales every bounded action space to ``[-1, 1]^d`` and asks for an
    entropy of ``-d`` there. Our densities live in action units, where an
    affine map with half-ranges ``h_j`` adds ``sum_j log h_j`` to every
    entropy, so the same concentration is ``-d + sum_j log h_j``. Without
    bounds (``None``) it is ``-d``.
    """
    if bounds is None:
        return -float(action_dim)
    return -float(action_dim) + float(bounds[1].log().sum())


def _check_action_dim(action_dim: int) -> None:
    if not isinstance(action_dim, int) or isinstance(action_dim, bool) or action_dim < 1:
        raise ValueError(f"action_dim must be a positive int, got {action_dim!r}")


def _check_same_shape(mean: Tensor, log_std: Tensor) -> None:
    if mean.shape != log_std.shape:
        raise ValueError(
            f"mean and log_std shapes differ: {tuple(mean.shape)} vs {tuple(log_std.shape)}"
        )


class DiagGaussian(ActionDistribution):
    """``a = centre + half_range * u`` with ``u ~ N(mean, diag(exp(log_std)^2))``.

    Args:
        mean: ``(..., d)``.
        log_std: ``(..., d)``, used as given (no clamp, as in SB3's PPO).
        centre, half_range: ``(d,)`` affine map to the action box; ``None`` for
            the identity.

    ``log_prob(a) = sum_j [ -(u_j - mean_j)^2 / (2 std_j^2) - log std_j - log(2 pi)/2
    - log h_j ]`` with ``u = (a - c) / h``; ``entropy = sum_j [ log(2 pi e)/2 + log std_j
    + log h_j ]``.
    """

    def __init__(
        self,
        mean: Tensor,
        log_std: Tensor,
        centre: Tensor | None = None,
        half_range: Tensor | None = None,
    ) -> None:
        _check_same_shape(mean, log_std)
        self.mean = mean
        self.log_std = log_std
        self.std = log_std.exp()
        self.centre = centre
        self.half_range = half_range

    def _to_action(self, u: Tensor) -> Tensor:
        if self.centre is None or self.half_range is None:
            return u
        return self.centre + self.half_range * u

    def _from_action(self, action: Tensor) -> Tensor:
        if self.centre is None or self.half_range is None:
            return action
        return (action - self.centre) / self.half_range

    def _log_scale(self) -> Tensor | float:
        """``sum_j log h_j``: the affine map's log-Jacobian."""
        return 0.0 if self.half_range is None else self.half_range.log().sum()

    def _check_action(self, action: Tensor) -> None:
        if action.shape[-1:] != self.mean.shape[-1:]:
            raise ValueError(
                f"action must have last dimension {self.mean.shape[-1]}, "
                f"got shape {tuple(action.shape)}"
            )

    def sample(self) -> Tensor:
        with torch.no_grad():
            return self.rsample()

    def rsample(self) -> Tensor:
        eps = torch.randn_like(self.mean)
        return self._to_action(self.mean + self.std * eps)

    def log_prob(self, action: Tensor) -> Tensor:
        self._check_action(action)
        u = self._from_action(action)
        white = (u - self.mean) / self.std
        per_dim = -0.5 * white * white - self.log_std - 0.5 * math.log(2.0 * math.pi)
        return per_dim.sum(-1) - self._log_scale()

    def entropy(self) -> Tensor:
        return (_HALF_LOG_2PI_E + self.log_std).sum(-1) + self._log_scale()

    @property
    def mode(self) -> Tensor:
        return self._to_action(self.mean)


class TanhDiagGaussian(ActionDistribution):
    """SB3's squashed Gaussian: ``a = centre + half_range * tanh(u)``, ``u ~ N(mean, std^2)``.

    Args:
        mean: ``(..., d)``.
        log_std: ``(..., d)``, clamped to ``[LOG_STD_MIN, LOG_STD_MAX]``.
        centre, half_range: ``(d,)``; ``None`` means the box ``(-1, 1)^d``.

    ``log_prob`` of a given action inverts the squash with ``atanh``, after
    clamping ``tanh(u)`` to ``[-1 + eps, 1 - eps]`` (``eps`` the dtype's machine
    epsilon) so that actions on the boundary stay finite. In float32 ``tanh(u)``
    rounds to +-1 once ``|u|`` exceeds about 9, so a saturated sample's
    ``log_prob`` cannot be recovered from the action alone: SAC should use
    :meth:`rsample_with_log_prob`, which never inverts the squash, and PPO an
    unsquashed head.

    ``entropy`` has no closed form: it is ``H[N(mean, std)] + sum_j log h_j +
    sum_j E[log(1 - tanh(u_j)^2)]``, the expectation by 64-node Gauss–Hermite
    quadrature (deterministic and differentiable; error <= 0.022 nats per
    dimension for ``log_std <= 2``, measured).
    """

    def __init__(
        self,
        mean: Tensor,
        log_std: Tensor,
        centre: Tensor | None = None,
        half_range: Tensor | None = None,
    ) -> None:
        _check_same_shape(mean, log_std)
        self.base = DiagGaussian(mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX))
        self.centre = centre
        self.half_range = half_range

    def _squash(self, u: Tensor) -> Tensor:
        t = torch.tanh(u)
        if self.centre is None or self.half_range is None:
            return t
        return self.centre + self.half_range * t

    def _log_scale(self) -> Tensor | float:
        return 0.0 if self.half_range is None else self.half_range.log().sum()

    def _log_prob_pre_squash(self, u: Tensor) -> Tensor:
        return self.base.log_prob(u) - log_one_minus_tanh_sq(u).sum(-1) - self._log_scale()

    def sample(self) -> Tensor:
        with torch.no_grad():
            return self.rsample()

    def rsample(self) -> Tensor:
        return self._squash(self.base.rsample())

    def rsample_with_log_prob(self) -> tuple[Tensor, Tensor]:
        # u = mean + std * eps makes (u - mean) / std equal to eps, so the
        # Gaussian term is written in eps: the same value and gradient as
        # log_prob(u), in fewer operations (this runs twice per SAC update).
        base = self.base
        eps = torch.randn_like(base.mean)
        u = torch.addcmul(base.mean, base.std, eps)
        per_dim = -0.5 * eps.square() - base.log_std - log_one_minus_tanh_sq(u)
        log_prob = per_dim.sum(-1) - (0.5 * math.log(2.0 * math.pi) * u.shape[-1])
        return self._squash(u), log_prob - self._log_scale()

    def log_prob(self, action: Tensor) -> Tensor:
        self.base._check_action(action)
        t = action
        if self.centre is not None and self.half_range is not None:
            t = (action - self.centre) / self.half_range
        eps = torch.finfo(t.dtype).eps
        u = torch.atanh(t.clamp(-1.0 + eps, 1.0 - eps))
        return self._log_prob_pre_squash(u)

    def entropy(self) -> Tensor:
        nodes, weights = _hermite_rule(self.base.mean.dtype, self.base.mean.device)
        u = self.base.mean.unsqueeze(-1) + self.base.std.unsqueeze(-1) * nodes
        expected_log_jac = (log_one_minus_tanh_sq(u) * weights).sum(-1)
        return self.base.entropy() + expected_log_jac.sum(-1) + self._log_scale()

    @property
    def mode(self) -> Tensor:
        return self._squash(self.base.mean)


class DiagGaussianHead(PolicyHead):
    """Raw ``(..., 2 d)`` = ``concat(mean, log_std)`` -> :class:`DiagGaussian`.

    Args:
        action_dim: ``d``.
        low, high: optional action bounds (``d`` entries or a scalar). With them
            the network's unit-scale Gaussian is mapped affinely onto the box
            (not clipped; see the module docstring).

    SAC target entropy: SB3's ``-d`` in the unit box, which is
    ``-d + sum_j log h_j`` in action units (:func:`unit_box_target_entropy`).
    """

    def __init__(
        self,
        action_dim: int,
        low: Sequence[float] | Tensor | float | None = None,
        high: Sequence[float] | Tensor | float | None = None,
    ) -> None:
        _check_action_dim(action_dim)
        self.action_dim = action_dim
        self.n_params = 2 * action_dim
        self._bounds = _bounds(action_dim, low, high)

    def distribution(self, params: Tensor) -> DiagGaussian:
        mean, log_std = split_mean_log_std(params, self.action_dim, type(self).__name__)
        if self._bounds is None:
            return DiagGaussian(mean, log_std)
        centre, half = (b.to(dtype=params.dtype, device=params.device) for b in self._bounds)
        return DiagGaussian(mean, log_std, centre, half)

    def default_target_entropy(self) -> float:
        return unit_box_target_entropy(self.action_dim, self._bounds)


class TanhGaussianHead(PolicyHead):
    """Raw ``(..., 2 d)`` = ``concat(mean, log_std)`` -> :class:`TanhDiagGaussian` on a box.

    Args:
        action_dim: ``d``.
        low, high: action bounds (``d`` entries or a scalar), both required.

    SAC target entropy: SB3's ``-d`` in the unit box, ``-d + sum_j log h_j`` in
    action units (:func:`unit_box_target_entropy`).
    """

    def __init__(
        self,
        action_dim: int,
        low: Sequence[float] | Tensor | float,
        high: Sequence[float] | Tensor | float,
    ) -> None:
        _check_action_dim(action_dim)
        bounds = _bounds(action_dim, low, high)
        if bounds is None:
            raise ValueError("TanhGaussianHead needs finite low and high action bounds")
        self.action_dim = action_dim
        self.n_params = 2 * action_dim
        self._bounds = bounds

    def distribution(self, params: Tensor) -> TanhDiagGaussian:
        mean, log_std = split_mean_log_std(params, self.action_dim, type(self).__name__)
        centre, half = (b.to(dtype=params.dtype, device=params.device) for b in self._bounds)
        return TanhDiagGaussian(mean, log_std, centre, half)

    def default_target_entropy(self) -> float:
        return unit_box_target_entropy(self.action_dim, self._bounds)


class GPPRotationHead(DiagGaussianHead):
    """GPP (docs/design.md): 8 raw outputs -> diagonal Gaussian over a raw 4-vector.

    The action is the raw 4-vector; the environment normalises it to a unit
    quaternion (w, x, y, z). SAC target entropy ``-4``.
    """

    def __init__(self) -> None:
        super().__init__(4)


class TanhGPPRotationHead(TanhGaussianHead):
    """GPP for SAC: 8 raw outputs -> squashed Gaussian over a raw 4-vector in ``(-1, 1)^4``.

    Normalisation is scale-free, so the unit box loses nothing. SAC target entropy ``-4``.
    """

    def __init__(self) -> None:
        super().__init__(4, -1.0, 1.0)
