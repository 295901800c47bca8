r"""A low-rank Chebyshev expansion of log N for fast float32 evaluation.

log N is a smooth (analytic) symmetric function of the three dispersions. In
the coordinate ``s = log(1 - z/KAPPA)`` it is close to linear at both ends
(``~ z/4`` near 0, ``~ -log|z|/2`` for large ``|z|``), so a tensor-product
Chebyshev series in

    x_i = 2 (s_i + MARGIN) / (S_MAX + 2 MARGIN) - 1,   S_MAX = log(1 + Z_MAX/KAPPA)

converges fast. Its coefficient tensor ``C`` (K x K x K) has rapidly decaying
multilinear singular values (about 4, 5e-4, 7e-7, 3e-9, ... in steps of four),
so a symmetric Tucker factorisation

    log N(z) ~= sum_{r,s,t} G[r,s,t] a_r(x_1) a_s(x_2) a_t(x_3),
    a(x) = [T_0(x), ..., T_{K-1}(x)] @ U,   U: K x R,

keeps about 2e-7 accuracy in log N with K = 32 and R = 10. Evaluating it is a handful
of small matrix products, and the gradient comes from the same Chebyshev
features through the exact differentiation matrix of the series. The C++
kernel ``bpp/kernels/chebyshev.cpp`` does all of it in one pass (about 3x
faster than the torch operations at batch 256, which are the fallback).

The expansion is built on first use from the exact quadrature (the sorted
sixth of a K^3 Chebyshev grid, well under a second) and kept for the life of
the process. The grid reaches slightly past both ends (``MARGIN``); points
with ``z > 0`` there are exact through ``N(z + c) = e^c N(z)``.
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache

import torch
from torch import Tensor

from bpp import kernels
from bpp.normalizers import quadrature

#: Largest |z_i| the expansion covers; rows beyond fall back to the quadrature.
Z_MAX = 1000.0
#: Scale of the log map s = log(1 - z/KAPPA).
KAPPA = 4.0
#: Chebyshev terms per axis and the Tucker rank.
TERMS = 32
RANK = 10
#: Extra room beyond both ends of [0, S_MAX], in s.
MARGIN = 0.05


def chebyshev_derivative_matrix(terms: int) -> Tensor:
    """``D`` with ``d/dx sum_k c_k T_k(x) = sum_k (D c)_k T_k(x)``, shape ``(K, K)``.

    From ``c'_{k-1} = c'_{k+1} + 2 k c_k`` (``c'_K = c'_{K-1} = 0``), with
    ``c'_0`` halved.
    """
    d = torch.zeros(terms + 1, terms, dtype=torch.float64)
    for k in range(terms - 1, 0, -1):
        d[k - 1] = d[k + 1]
        d[k - 1, k] += 2.0 * k
    d = d[:terms]
    d[0] /= 2.0
    return d


class ChebyshevTable:
    """``log N`` and its gradient from a symmetric Tucker-compressed Chebyshev series.

    Args:
        factors: ``U`` of shape ``(K, R)`` (the same for all three axes).
        core: ``G`` of shape ``(R, R, R)``, symmetric under permutations.
        s_max: upper end of the covered range in ``s``.
    """

    def __init__(self, factors: Tensor, core: Tensor, s_max: float) -> None:
        terms, rank = factors.shape
        self.rank = rank
        self.degrees = torch.arange(terms, dtype=torch.float64)
        self.scale = 2.0 / (s_max + 2.0 * MARGIN)
        self.shift = torch.tensor(self.scale * MARGIN - 1.0, dtype=torch.float64)
        # [U | scale D U]: T(x) @ this gives a(x) and (z - KAPPA) da/dz in one
        # product, since x = scale log(1 - z/KAPPA) + shift has
        # dx/dz = scale / (z - KAPPA).
        derivative = self.scale * chebyshev_derivative_matrix(terms) @ factors
        self.factors = torch.cat([factors, derivative], dim=1)
        # core[r, s, t] with t contracted first: (R, R*R), so that
        # a_t @ core_flat pairs the third axis with the (first, second) pair.
        self.core64 = core.permute(2, 0, 1).reshape(rank, rank * rank).contiguous()
        self.core32 = self.core64.float()
        self.core = core.contiguous()
        self.native = (terms, rank) == (TERMS, RANK) and kernels.load("chebyshev")
        # The torch path's constants, copied once to each device that asks.
        self._constants: dict[torch.device, tuple[Tensor, ...]] = {}

    def _on(self, device: torch.device) -> tuple[Tensor, ...]:
        """``(degrees, factors, core64, core32, shift)`` on ``device``."""
        if device not in self._constants:
            tensors = (self.degrees, self.factors, self.core64, self.core32, self.shift)
            self._constants[device] = tuple(t.to(device) for t in tensors)
        return self._constants[device]

    @staticmethod
    def covers(z: Tensor) -> Tensor:
        """Rows ``(...,)`` inside the covered range ``[-Z_MAX, 0]^3``."""
        return ((z >= -Z_MAX) & (z <= 0)).all(dim=-1)

    def __call__(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """log N and its gradient, ``(B,)`` and ``(B, 3)`` in float32, for ``z`` ``(B, 3)``.

        ``z`` is float32 inside the covered range, on any device. A CPU ``z``
        is evaluated by the fused C++ kernel (:mod:`bpp.kernels`) where it is
        available, anything else by :meth:`evaluate_torch`; both accumulate
        in float64.
        """
        if self.native and z.is_cpu:
            return torch.ops.bpp.chebyshev_log_normalizer(
                z.contiguous(), self.factors, self.core, self.scale, float(self.shift), KAPPA
            )
        value, grad = self.evaluate_torch(z)
        return value.float(), grad

    def evaluate_torch(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """The same in torch operations: log N ``(B,)`` in float64, gradient in float32.

        ``z`` is ``(B, 3)`` inside the covered range, on any device (no host
        synchronisation). The value is contracted
        in float64: the leading core entries are O(1), and float32 there would
        lose about 1e-5 in log N. The gradient needs only float32's relative
        accuracy.
        """
        batch, rank = z.shape[0], self.rank
        degrees, factors, core64, core32, shift = self._on(z.device)
        x = torch.add(shift, torch.log1p(z.double().mul_(-1.0 / KAPPA)), alpha=self.scale)
        cheb = torch.cos(torch.acos(x)[..., None] * degrees)  # T_k(x): (B, 3, K)
        a_da = cheb @ factors  # (B, 3, 2R): a and da/dx per axis
        a = a_da[..., :rank]
        value = (
            (a[:, 0, :, None] * a[:, 1, None, :]).view(batch, rank * rank) * (a[:, 2] @ core64)
        ).sum(-1)
        a32 = a.float()
        # For axis i, the outer product of the other two axes' a: (B, 3, R*R);
        # d f / d x_i = <pair_i, da_i @ core> by the core's symmetry.
        left = torch.stack([a32[:, 1], a32[:, 0], a32[:, 0]], dim=1)
        right = torch.stack([a32[:, 2], a32[:, 2], a32[:, 1]], dim=1)
        pair = (left[..., :, None] * right[..., None, :]).view(batch, 3, -1)
        grad = (pair * (a_da[..., rank:].float() @ core32)).sum(-1)
        return value, grad.div_(z.float() - KAPPA)


@lru_cache(maxsize=1)
def chebyshev_table() -> ChebyshevTable:
    """Build (once per process) the expansion from the exact quadrature."""
    s_max = math.log1p(Z_MAX / KAPPA)
    k = torch.arange(TERMS, dtype=torch.float64)
    nodes = torch.cos(math.pi * (k + 0.5) / TERMS)  # Chebyshev points of the first kind
    s = (nodes - (MARGIN * 2.0 / (s_max + 2.0 * MARGIN) - 1.0)) * (s_max + 2.0 * MARGIN) / 2.0
    z_axis = -KAPPA * torch.expm1(s)
    # log N is symmetric: evaluate i <= j <= k only, then fill every permutation.
    idx = torch.combinations(torch.arange(TERMS), r=3, with_replacement=True)
    values = torch.cat([quadrature.moments_any(z_axis[chunk])[0] for chunk in idx.split(65536)])
    grid = torch.empty(TERMS, TERMS, TERMS, dtype=torch.float64)
    for perm in itertools.permutations(range(3)):
        p = idx[:, list(perm)]
        grid[p[:, 0], p[:, 1], p[:, 2]] = values
    # Discrete Chebyshev transform along each axis.
    transform = (2.0 / TERMS) * torch.cos(k[:, None] * torch.acos(nodes)[None, :])
    transform[0] /= 2.0
    coef = torch.einsum("ai,ijk->ajk", transform, grid)
    coef = torch.einsum("bj,ajk->abk", transform, coef)
    coef = torch.einsum("ck,abk->abc", transform, coef)
    # Symmetric Tucker (HOSVD): one factor for all three axes.
    u, _, _ = torch.linalg.svd(coef.reshape(TERMS, TERMS * TERMS), full_matrices=False)
    u = u[:, :RANK].contiguous()
    core = torch.einsum("ijk,ia->ajk", coef, u)
    core = torch.einsum("ajk,jb->abk", core, u)
    core = torch.einsum("abk,kc->abc", core, u)
    return ChebyshevTable(u, core, s_max)
