r"""The Bingham normaliser on S^3 by a z-adapted 1-D quadrature (the reference path).

For sorted dispersions ``z1 <= z2 <= z3 <= 0`` (the fourth is 0), docs/design.md's
identity is

.. math::

    N(z) = 2\pi^2 \int_0^1 e^{t z_2}\, I_0^e\!\big(\tfrac{t (z_2 - z_1)}{2}\big)\,
           I_0^e\!\big(\tfrac{(1 - t)(-z_3)}{2}\big)\, dt .

Substituting ``t = sin^2(phi)`` (``dt = sin(2 phi) dphi``) turns the
square-root-like onsets of both Bessel factors into smooth ones, and then every
feature near ``phi = 0`` has width about ``1/sqrt(|z1|)`` (the Bessel onset)
or ``1/sqrt(|z2|)`` (the exponential decay). Each element therefore gets its
own nodes:

* the integral is truncated at ``t_max = min(1, K/|z2|)``, where
  ``exp(t z2) < e^{-K}``;
* an inner Gauss–Legendre panel covers ``phi in [0, b]``, ``b = c/sqrt(1 - z1)``;
* an outer panel covers ``[b, Phi]`` in the variable ``log(phi)``, which makes
  the algebraic tails between the two scales smooth.

With 16 + 24 nodes this agrees with an independent mpmath evaluation to about
5e-12 in log N over [-1000, 0]^3 (see benchmarks/normalizer.py).

Derivatives come from the same nodes. Writing the first circle integral as
``exp(s) I0(a)`` with ``s = t (z1 + z2)/2`` and ``a = t (z2 - z1)/2`` keeps
every formula smooth at ties, where the scaled ``i0e`` form has a kink:

* ``dN/dz1 ~ t/2 e^{t z2} (I0e(a) - I1e(a)) I0e(c)``,
* ``dN/dz2 ~ t/2 e^{t z2} (I0e(a) + I1e(a)) I0e(c)``,
* ``dN/dz3 ~ (1-t)/2 e^{t z2} I0e(a) (I0e(c) - I1e(c))``, with ``c = (1-t)(-z3)/2``,

and the second derivatives use ``I0'' = I0 - I1/x`` (see :func:`moments`).
"""

from __future__ import annotations

import math
from functools import cache

import torch
from torch import Tensor

LOG_SURFACE_AREA = math.log(2.0 * math.pi**2)

#: exp(t z2) < e^{-K} beyond the truncation point.
TRUNCATION_K = 40.0
#: Inner panel width in units of 1/sqrt(1 - z1).
INNER_SCALE = 2.0
#: Nodes in the inner and outer panels.
INNER_NODES = 16
OUTER_NODES = 24


@cache
def gauss_legendre(n: int) -> tuple[Tensor, Tensor]:
    """Gauss–Legendre nodes and weights on ``[0, 1]`` (float64), by Golub–Welsch."""
    k = torch.arange(1, n, dtype=torch.float64)
    off = k / torch.sqrt(4.0 * k * k - 1.0)
    jacobi = torch.diag(off, 1) + torch.diag(off, -1)
    nodes, vecs = torch.linalg.eigh(jacobi)
    weights = 2.0 * vecs[0] ** 2
    return (nodes + 1.0) / 2.0, weights / 2.0


def _nodes(z1: Tensor, z2: Tensor) -> tuple[Tensor, Tensor]:
    """Per-element angles ``phi`` (..., n) and weights (..., n) on ``[0, Phi]``."""
    xi, wi = (a.to(z1) for a in gauss_legendre(INNER_NODES))
    xo, wo = (a.to(z1) for a in gauss_legendre(OUTER_NODES))
    p = -z2
    t_max = torch.clamp(TRUNCATION_K / p.clamp_min(TRUNCATION_K), max=1.0)
    phi_max = torch.asin(torch.sqrt(t_max))
    b = torch.minimum(INNER_SCALE * torch.rsqrt(1.0 - z1), 0.5 * phi_max)
    log_b = torch.log(b)
    span = torch.log(phi_max) - log_b
    phi_out = torch.exp(log_b[..., None] + span[..., None] * xo)
    phi = torch.cat([b[..., None] * xi, phi_out], dim=-1)
    w = torch.cat([b[..., None] * wi, span[..., None] * wo * phi_out], dim=-1)
    return phi, w


def _i1e_over_x(x: Tensor, i1e: Tensor) -> Tensor:
    """``I1e(x)/x``, with its limit 1/2 - x/2 near 0 (no 0/0)."""
    small = x < 1e-6
    return torch.where(small, 0.5 - 0.5 * x, i1e / torch.where(small, torch.ones_like(x), x))


def moments(z_sorted: Tensor, hessian: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
    """log N, its gradient and (optionally) its Hessian for sorted ``z <= 0``.

    Args:
        z_sorted: ``(..., 3)``, ascending, all ``<= 0``.
        hessian: also return ``d^2 log N / dz dz`` of shape ``(..., 3, 3)``.

    Returns:
        ``(log_n (...,), grad (..., 3), hess (..., 3, 3) or None)``. ``grad``
        is the vector of second moments ``E[(m_i . x)^2]``.
    """
    z1, z2, z3 = z_sorted.unbind(-1)
    phi, w = _nodes(z1, z2)
    sin_phi = torch.sin(phi)
    t = sin_phi * sin_phi
    omt = 1.0 - t
    a = (0.5 * (z2 - z1))[..., None] * t
    c = (-0.5 * z3)[..., None] * omt
    n = phi.shape[-1]
    bessel_args = torch.cat([a, c], dim=-1)
    i0 = torch.special.i0e(bessel_args)
    i1 = torch.special.i1e(bessel_args)
    a0, c0 = i0[..., :n], i0[..., n:]
    a1, c1 = i1[..., :n], i1[..., n:]
    # weight * Jacobian * exponential factor, shared by every integrand.
    e = w * torch.sin(2.0 * phi) * torch.exp(z2[..., None] * t)
    ec = e * c0
    integral = (ec * a0).sum(-1)
    half_t = 0.5 * t
    half_omt = 0.5 * omt
    d1 = ec * half_t * (a0 - a1)
    d2 = ec * half_t * (a0 + a1)
    d3 = e * a0 * half_omt * (c0 - c1)
    grad = torch.stack([d1.sum(-1), d2.sum(-1), d3.sum(-1)], dim=-1) / integral[..., None]
    log_n = LOG_SURFACE_AREA + torch.log(integral)
    if not hessian:
        return log_n, grad, None
    # Second derivatives of N (divided by the common factors), then of log N.
    qa = _i1e_over_x(a, a1)
    qc = _i1e_over_x(c, c1)
    tt = half_t * half_t
    n11 = (ec * tt * (2.0 * a0 - 2.0 * a1 - qa)).sum(-1)
    n22 = (ec * tt * (2.0 * a0 + 2.0 * a1 - qa)).sum(-1)
    n12 = (ec * tt * qa).sum(-1)
    c3 = half_omt * (c0 - c1)
    n13 = (e * half_t * (a0 - a1) * c3).sum(-1)
    n23 = (e * half_t * (a0 + a1) * c3).sum(-1)
    n33 = (e * a0 * half_omt * half_omt * (2.0 * c0 - 2.0 * c1 - qc)).sum(-1)
    second = (
        torch.stack(
            [
                torch.stack([n11, n12, n13], -1),
                torch.stack([n12, n22, n23], -1),
                torch.stack([n13, n23, n33], -1),
            ],
            dim=-2,
        )
        / integral[..., None, None]
    )
    hess = second - grad[..., :, None] * grad[..., None, :]
    return log_n, grad, hess


def moments_any(z: Tensor, hessian: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
    """:func:`moments` for three arbitrary real dispersions ``(B, 3)`` in any order.

    The fourth dispersion is 0. ``N(d + c) = e^c N(d)`` over all four
    dispersions ``d = (z, 0)`` moves the largest to 0; the quadrature runs on
    the other three, sorted, and the results are mapped back to ``z``'s slots.
    The fourth slot's second moment is ``1 - sum`` of the others, and each row
    and column of the 4x4 Hessian sums to 0 (``sum_i x_i^2 = 1``).
    """
    batch = z.shape[0]
    four = torch.cat([z, torch.zeros_like(z[:, :1])], dim=-1)
    top = four.max(dim=-1).values
    shifted, order = torch.sort(four - top[:, None], dim=-1)  # last entry is 0
    log_n, grad3, hess3 = moments(shifted[:, :3], hessian=hessian)
    inverse = torch.argsort(order, dim=-1)
    grad4 = torch.cat([grad3, 1.0 - grad3.sum(-1, keepdim=True)], dim=-1)
    grad = torch.gather(grad4, -1, inverse)[:, :3]
    hess = None
    if hess3 is not None:
        hess4 = z.new_zeros(batch, 4, 4)
        hess4[:, :3, :3] = hess3
        hess4[:, :3, 3] = -hess3.sum(-1)
        hess4[:, 3, :3] = -hess3.sum(-2)
        hess4[:, 3, 3] = hess3.sum((-1, -2))
        rows = torch.gather(hess4, 1, inverse[:, :, None].expand(-1, 4, 4))
        hess = torch.gather(rows, 2, inverse[:, None, :].expand(-1, 4, 4))[:, :3, :3]
    return top + log_n, grad, hess
