r"""The exact Bingham log-normaliser ``log N(z)`` on S^3, with exact derivatives.

``N(z) = \int_{S^3} exp(\sum_i z_i x_i^2) dS(x)`` against the surface measure
(total area ``2 pi^2``), for dispersions ``z = (z1, z2, z3) <= 0`` (the fourth
is 0). So ``log N(0) = log(2 pi^2)``.

Two evaluation paths, both accurate to their dtype:

* float64 (and any dtype other than float32): the z-adapted quadrature of
  :mod:`bpp.normalizers.quadrature`, about 1e-11 in log N.
* float32, on any device: the Tucker-compressed Chebyshev series of
  :mod:`bpp.normalizers.chebyshev_table` (at most about 3e-7 in log N,
  float32's own rounding of values up to ~10), evaluated on the CPU by one
  fused C++ kernel (:mod:`bpp.kernels`) where it builds and by torch
  operations otherwise (and on other devices), with rows outside
  ``[-1000, 0]^3`` sent to the quadrature.

Derivatives: ``d log N / dz_i = E[x_i^2]`` (the second moments) comes out of
the same pass, so a backward costs one multiply. Second derivatives (needed
for gradients of the entropy) are computed exactly by the quadrature when
autograd asks for them.

Validity: any order of ``z`` (sorted internally), ties included, and any real
values (positive ones through ``N(z + c) = e^c N(z)`` over all four
dispersions; the Bingham distribution itself needs ``z <= 0``). Accurate to
about 1e-10 in float64 for ``|z_i| <= 1e5`` (checked against mpmath); beyond
that values stay finite, but the quadrature's resolution of the
``1/sqrt|z|`` boundary layer degrades slowly.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from bpp.normalizers import quadrature
from bpp.normalizers.chebyshev_table import Z_MAX, chebyshev_table

__all__ = ["ExactNormalizer", "log_normalizer", "log_normalizer_and_moments", "second_moments"]


def _check(z: Tensor, bound: float | None) -> None:
    """Validate the shape and dtype of ``z`` and the ``bound`` (no host synchronisation)."""
    if z.shape[-1:] != (3,):
        raise ValueError(f"z must have shape (..., 3), got {tuple(z.shape)}")
    if not z.is_floating_point():
        raise ValueError(f"z must be a floating-point tensor, got {z.dtype}")
    if bound is not None and not (isinstance(bound, int | float) and 0.0 <= bound < math.inf):
        raise ValueError(f"bound must be a finite number >= 0 or None, got {bound!r}")


def _extremes(z: Tensor) -> tuple[float, float]:
    """The smallest and largest entries of ``z`` (one host synchronisation); NaN/inf raise."""
    lo, hi = torch.stack(list(torch.aminmax(z))).tolist()
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError("z contains NaN or infinite values")
    return lo, hi


def _quadrature(z: Tensor, hessian: bool) -> tuple[Tensor, Tensor, Tensor | None]:
    """The quadrature path on ``z`` (B, 3), in float64, results in ``z``'s order."""
    return quadrature.moments_any(z.to(torch.float64), hessian=hessian)


@torch.no_grad()
def _value_and_grad(z: Tensor, bound: float | None) -> tuple[Tensor, Tensor]:
    """log N ``(B,)`` and ``d log N/dz`` ``(B, 3)`` for flat ``z`` ``(B, 3)``, in ``z.dtype``.

    ``bound`` as in :func:`log_normalizer`: given, ``z`` is not checked, and a
    float32 ``z`` within the table's range needs no host synchronisation.
    """
    if bound is None:
        lo, hi = _extremes(z)
    if z.dtype != torch.float32:
        log_n, grad, _ = _quadrature(z, hessian=False)
        return log_n.to(z.dtype), grad.to(z.dtype)
    table = chebyshev_table()
    if bound is not None:
        if bound <= Z_MAX:
            return table(z)
        lo, hi = _extremes(z)
    if lo >= -Z_MAX and hi <= 0.0:
        return table(z)
    inside = table.covers(z)
    log_n = z.new_empty(z.shape[0])
    grad = z.new_empty(z.shape[0], 3)
    if bool(inside.any()):
        log_n[inside], grad[inside] = table(z[inside])
    outside = ~inside
    log_n_out, grad_out, _ = _quadrature(z[outside], hessian=False)
    log_n[outside], grad[outside] = log_n_out.float(), grad_out.float()
    return log_n, grad


class _SecondMoments(torch.autograd.Function):
    """``E[x_i^2] = d log N/dz_i``, already computed; its backward is the exact Hessian."""

    @staticmethod
    def forward(ctx, z: Tensor, grad: Tensor) -> Tensor:
        ctx.save_for_backward(z)
        return grad.clone()

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor, None]:
        (z,) = ctx.saved_tensors
        _, _, hess = _quadrature(z, hessian=True)
        assert hess is not None  # hessian=True always computes it
        return (hess.to(z.dtype) @ grad_out[..., None])[..., 0], None


class _LogNormalizer(torch.autograd.Function):
    """log N, already computed with its gradient; the backward costs one multiply."""

    @staticmethod
    def forward(ctx, z: Tensor, log_n: Tensor, grad: Tensor) -> Tensor:
        ctx.save_for_backward(z, grad)
        return log_n.clone()

    @staticmethod
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor, None, None]:
        z, grad = ctx.saved_tensors
        if torch.is_grad_enabled():
            # create_graph=True: keep the path to the Hessian.
            grad = _SecondMoments.apply(z, grad)
        return grad_out[..., None] * grad, None, None


def log_normalizer_and_moments(z: Tensor, bound: float | None = None) -> tuple[Tensor, Tensor]:
    """``(log N(z), E[x_i^2])`` from one evaluation, shapes ``(...,)`` and ``(..., 3)``.

    Both are differentiable as in :func:`log_normalizer` and
    :func:`second_moments`; use this when both are needed (the entropy).
    ``bound`` as in :func:`log_normalizer`.
    """
    _check(z, bound)
    flat = z.reshape(-1, 3)
    log_n, grad = _value_and_grad(flat, bound)
    return (
        _LogNormalizer.apply(flat, log_n, grad).reshape(z.shape[:-1]),
        _SecondMoments.apply(flat, grad).reshape(z.shape),
    )


def log_normalizer(z: Tensor, bound: float | None = None) -> Tensor:
    """Exact ``log N(z)`` of the Bingham distribution on S^3.

    Args:
        z: dispersions ``(..., 3)`` in any order (``<= 0`` for a Bingham
            distribution). The fourth dispersion (of the mode) is 0.
        bound: the caller's guarantee that ``-bound <= z <= 0`` (finite), as
            :meth:`Bingham.from_vector` has by construction. ``z`` is then
            not checked for NaN or range, and a float32 ``z`` with ``bound <=
            1000`` (the Chebyshev table's range) is evaluated without any
            host synchronisation, on any device. ``None`` (default): checked,
            which costs one synchronisation.

    Returns:
        ``(...,)`` tensor of ``log N``, differentiable twice in ``z``.

    Raises:
        ValueError: wrong shape, non-float dtype, a bad ``bound``, or NaN/inf
            entries (checked only without ``bound``).
    """
    _check(z, bound)
    flat = z.reshape(-1, 3)
    log_n, grad = _value_and_grad(flat, bound)
    return _LogNormalizer.apply(flat, log_n, grad).reshape(z.shape[:-1])


def second_moments(z: Tensor) -> Tensor:
    """``E[x_i^2]`` for ``i = 1..3`` under ``Bingham(I, z)``, shape ``(..., 3)``.

    Equal to ``d log N / dz`` and differentiable (its derivative is the exact
    Hessian of ``log N``).
    """
    return log_normalizer_and_moments(z)[1]


class ExactNormalizer:
    """The default :class:`~bpp.normalizers.base.Normalizer`: exact log N and exact b."""

    def log_normalizer(self, z: Tensor) -> Tensor:
        """Exact ``log N(z)``; see :func:`log_normalizer`."""
        return log_normalizer(z)

    def envelope_b(self, z: Tensor) -> Tensor:
        """The optimal ACG envelope constant (:func:`bpp.distributions.kent.optimal_envelope_b`)."""
        from bpp.distributions.kent import optimal_envelope_b

        return optimal_envelope_b(z)
