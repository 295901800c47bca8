r"""Kent, Ganeiber and Mardia (2013) rejection sampling for the Bingham on S^3.

Work in the eigenbasis of the distribution (``x = M w``), where the target is
``f*(w) = exp(-w^T A w)`` with ``A = diag(lambda)``, ``lambda = (-z1, -z2,
-z3, 0) >= 0``. The envelope is the angular central Gaussian
``g*(w) = (w^T Omega w)^{-2}`` with ``Omega = I + 2 A / b``, which is sampled
by ``y ~ N(0, Omega^{-1})``, ``w = y / |y|``. For any ``0 < b <= 4``,

    f*(w) <= M*(b) g*(w),   M*(b) = exp(-(4 - b)/2) (4/b)^2,

so a proposal is accepted with probability ``f*(w) / (M*(b) g*(w))``. The
bound is tightest at the root of ``sum_i 1/(b + 2 lambda_i) = 1``, which lies
in ``[1, 4]`` (the left side exceeds 1 at ``b = 1`` and is at most 1 at
``b = 4``); :func:`optimal_envelope_b` solves it by Newton's method.

The expected acceptance rate is known exactly:

    P(accept) = N(z) / (M*(b) * 2 pi^2 * prod_i (1 + 2 lambda_i / b)^{-1/2}).

On CPU float32/float64 tensors the solve and the sampler run as fused C++
loops (``bpp/kernels/kent.cpp``, :func:`bpp.kernels.load`) where the kernel
can be built; the torch code here is the fallback and the reference the tests
compare it with.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from bpp import kernels

LOG_SURFACE_AREA = math.log(2.0 * math.pi**2)
#: Proposal rounds before the sampler gives up with an error (over 2300
#: proposals per row by then, so a valid envelope never gets near this).
MAX_ROUNDS = 40
#: Proposals per row in the torch sampler's first round off the CPU (all rows
#: at once, no host synchronisation), and the most per pending row in a round.
FIRST_ROUND = 16
MAX_PER_ROW = 64


def native_available(*tensors: Tensor) -> bool:
    """Whether the C++ kernel takes these tensors: CPU, one float32/float64 dtype, kernel built."""
    dtype = tensors[0].dtype
    return (
        (dtype is torch.float32 or dtype is torch.float64)
        and all(t.is_cpu and t.dtype is dtype for t in tensors)
        and kernels.load("kent")
    )


def optimal_envelope_b(z: Tensor) -> Tensor:
    """The ``b`` in ``[1, 4]`` solving ``sum_i 1/(b + 2 lambda_i) = 1``, shape ``(...,)``.

    Solved for ``c = 1/b`` in ``[1/4, 1]``, where the equation reads
    ``g(c) = c (1 + sum_{i<=3} 1 / (1 + 2 lambda_i c)) - 1 = 0`` with ``g``
    increasing and concave: exactly linear at ``lambda = 0`` and nearly
    linear for large ``lambda``. Newton's method (clamped to the bracket)
    from one fixed-point step ``c = 1/(1 + sum_i 1/(1 + lambda_i/2))``
    reaches 2e-11 relative error in 3 steps and machine precision in 4, over
    ``|z_i| <= 1e5`` (tests/test_bingham.py checks the residual).
    A fixed count keeps the solve free of host synchronisation. Not
    differentiable: the envelope is a sampling device, not part of the model.
    """
    if native_available(z):
        flat = torch.ops.bpp.kent_envelope_b(z.detach().reshape(-1, 3))
        return flat.reshape(z.shape[:-1])
    iterations = 3 if z.dtype == torch.float32 else 4
    with torch.no_grad():
        # Component-first layout: reductions over a leading axis of 3 are fast.
        two_lam = (-2.0 * z).movedim(-1, 0).contiguous()
        # Start from one fixed-point step at c = 1/4 (the root when lambda = 0).
        c = torch.reciprocal(torch.reciprocal(two_lam * 0.25 + 1.0).sum(0) + 1.0)
        for _ in range(iterations):
            inv_d = torch.reciprocal(two_lam * c + 1.0)
            g = c * (1.0 + inv_d.sum(0)) - 1.0
            slope = 1.0 + (inv_d * inv_d).sum(0)
            c = (c - g / slope).clamp_(0.25, 1.0)
        return torch.reciprocal(c)


def log_envelope_bound(b: Tensor) -> Tensor:
    """``log M*(b) = -(4 - b)/2 + 2 log(4/b)``."""
    return -(4.0 - b) / 2.0 + 2.0 * torch.log(4.0 / b)


def acceptance_rate(z: Tensor, log_normalizer: Tensor, b: Tensor) -> Tensor:
    """Exact expected acceptance probability of one proposal, shape ``(...,)``."""
    log_acg = LOG_SURFACE_AREA - 0.5 * torch.log1p(-2.0 * z / b[..., None]).sum(-1)
    return torch.exp(log_normalizer - log_envelope_bound(b) - log_acg)


def propose_directions(eps: Tensor, z: Tensor, b: Tensor) -> Tensor:
    """ACG proposals in the eigenbasis, component-first: ``w = y/|y|``, ``(4, n)``.

    ``y_i = eps_i / sqrt(1 + 2 lambda_i / b)`` with ``eps`` ``(4, n)``, ``z``
    ``(n, 3)`` and ``b`` ``(n,)``. Differentiable in ``z`` for fixed ``eps``
    and ``b``: this is the pathwise (reparameterisation) gradient of the
    envelope that ``Bingham.rsample`` uses for ``z``.
    """
    y = torch.cat([eps[:3] * torch.rsqrt(1.0 - 2.0 * z.T / b), eps[3:]], dim=0)
    return y * torch.rsqrt((y * y).sum(0))


def log_density_ratio(w: Tensor, z: Tensor, b: Tensor, log_normalizer: Tensor) -> Tensor:
    """``log q(w) - log r(w)``, the Bingham over the ACG proposal density, ``(n,)``.

    ``w`` is component-first ``(4, n)`` in the eigenbasis, ``z`` ``(n, 3)``,
    ``b`` ``(n,)`` and ``log_normalizer`` ``log N(z)`` ``(n,)``. With
    ``Omega = diag(1 - 2 z / b, 1)``, ``q(w) = exp(sum_i z_i w_i^2) / N(z)``
    and ``r(w) = |Omega|^{1/2} (w^T Omega w)^{-2} / (2 pi^2)``; on the sphere
    ``w^T Omega w = 1 - (2/b) sum_i z_i w_i^2``. Differentiable in ``w``,
    ``z`` and ``log_normalizer``: its gradient along the reparameterised
    ``w(eps, z)`` is the score that makes ``Bingham.rsample_with_score``
    unbiased (Naesseth et al. 2017).
    """
    zq = (z.T * w[:3] * w[:3]).sum(0)
    b = b.detach()
    return (
        zq
        + 2.0 * torch.log1p(-2.0 * zq / b)
        - 0.5 * torch.log1p(-2.0 * z / b[:, None]).sum(-1)
        - log_normalizer
        + LOG_SURFACE_AREA
    )


def rotate(M: Tensor, w: Tensor) -> Tensor:
    """``x = M w`` for ``M`` ``(n, 4, 4)`` and component-first ``w`` ``(4, n)``: ``(n, 4)``."""
    # Four scaled columns: cheaper than a batch of 4x4 matvecs.
    x = M[:, :, 0] * w[0, :, None]
    for j in range(1, 4):
        x = x + M[:, :, j] * w[j, :, None]
    return x


def sample(
    z: Tensor, b: Tensor, M: Tensor, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """One Bingham sample per row: ``x`` ``(n, 4)``, noise ``eps`` ``(4, n)``, proposals ``(n,)``.

    ``z`` ``(n, 3)``, ``b`` ``(n,)`` and ``M`` ``(n, 4, 4)``; no gradient.
    ``x = M w`` with ``w = propose_directions(eps, z, b)``, so ``eps`` lets a
    caller rebuild ``x`` differentiably (only its direction matters).

    Uses the C++ kernel where :func:`native_available`, else
    :func:`sample_standard_normals`; both are exact and raise
    ``RuntimeError`` ("no accepted proposal") for rows whose envelope never
    accepts. The kernel gives each pending row one proposal per round while
    many are pending, so almost no proposal is drawn in vain, and takes the
    accept test's uniform from the proposal's own length: ``|eps|^2 / 2`` is
    Gamma(2, 1) and independent of the direction, so ``u = exp(-t) (1 + t)``
    is uniform and independent of ``w``. The accepted ``eps`` is then not
    ``chi_4``-distributed in length, which nothing downstream uses.
    """
    if native_available(z, b, M):
        return torch.ops.bpp.kent_sample(z.detach(), b.detach(), M.detach(), generator)
    with torch.no_grad():
        eps, proposals = sample_standard_normals(z, b, generator)
        return rotate(M, propose_directions(eps, z, b)), eps, proposals


def sample_standard_normals(
    z: Tensor,
    b: Tensor,
    generator: torch.Generator | None = None,
    first_round: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Accepted proposal noises ``eps`` ``(4, n)`` and proposal counts ``(n,)``.

    ``z`` is ``(n, 3)`` and ``b`` is ``(n,)``; one accepted sample is drawn
    per row. The first round gives every row ``first_round`` i.i.d.
    proposals at once and keeps the first accepted one, with masks and fixed
    shapes: no host synchronisation. Then one check finds out whether any row
    is left, and rows still pending get four times as many proposals per
    round as in the one before (at most :data:`MAX_PER_ROW`), compacted, up to
    :data:`MAX_ROUNDS` rounds in all. Keeping the first accepted proposal of
    each row's own sequence is the same as proposing one at a time, so the
    samples are exact. After :data:`MAX_ROUNDS` rounds a ``RuntimeError``
    names the offending dispersions.

    ``first_round`` defaults to 1 on the CPU, where synchronising is free and
    fewer proposals are cheaper, and to :data:`FIRST_ROUND` elsewhere: with an
    acceptance rate of at least 0.447 a row is then left pending with
    probability below 1e-4, so a batch almost always finishes with that one
    check as its only synchronisation.
    """
    if first_round is None:
        first_round = 1 if z.device.type == "cpu" else FIRST_ROUND
    if first_round < 1:
        raise ValueError(f"first_round must be >= 1, got {first_round}")
    with torch.no_grad():
        # Per-row constants, component-first so that one gather compacts them:
        # rows 0-2 lambda_i, 3-5 1/(1 + 2 lambda_i / b), 6 2/b, 7 -log M*(b).
        lam = -z.T
        two_over_b = 2.0 / b
        rows = torch.cat(
            [
                lam,
                torch.reciprocal(lam * two_over_b + 1.0),
                two_over_b[None],
                -log_envelope_bound(b)[None],
            ]
        )

        def propose(rows: Tensor, per_row: int) -> tuple[Tensor, Tensor, Tensor]:
            """``per_row`` proposals for each of the ``m`` columns of ``rows``.

            Returns whether any was accepted ``(m,)``, the index of the first
            accepted one ``(m,)`` (0 where none was) and its noise ``(4, m)``.
            """
            m = rows.shape[1]
            e = torch.randn(4, m, per_row, dtype=z.dtype, device=z.device, generator=generator)
            e2 = e * e
            y2 = e2[:3] * rows[3:6, :, None]
            quad_a = (y2 * rows[:3, :, None]).sum(0) / (y2.sum(0) + e2[3])  # w^T A w
            # log of f*(w) / (M* g*(w)) = -w^T A w + 2 log(w^T Omega w) - log M*.
            log_accept = 2.0 * torch.log1p(quad_a * rows[6, :, None]) - quad_a + rows[7, :, None]
            u = torch.rand(m, per_row, dtype=z.dtype, device=z.device, generator=generator)
            accepted = torch.log(u) < log_accept
            # argmax returns the first maximal index: the first accepted proposal.
            first = accepted.to(torch.uint8).argmax(-1)
            chosen = e.gather(2, first.expand(4, m)[..., None])[..., 0]
            return accepted.any(-1), first, chosen

        done, first, eps = propose(rows, first_round)
        proposals = torch.where(done, first + 1, first_round)
        if bool(done.all()):
            return eps, proposals
        pending = (~done).nonzero()[:, 0]
        rows = rows[:, pending]
        per_row = first_round
        for _ in range(MAX_ROUNDS - 1):
            per_row = min(4 * per_row, MAX_PER_ROW)
            done, first, chosen = propose(rows, per_row)
            hit = done.nonzero()[:, 0]
            eps[:, pending[hit]] = chosen[:, hit]
            proposals[pending[hit]] += first[hit] + 1
            miss = (~done).nonzero()[:, 0]
            pending = pending[miss]
            proposals[pending] += per_row
            rows = rows[:, miss]
            if pending.numel() == 0:
                return eps, proposals
        bad = z[pending[:3]].tolist()
        raise RuntimeError(
            f"Bingham sampler: {pending.numel()} rows had no accepted proposal after "
            f"{MAX_ROUNDS} rounds (first dispersions: {bad}); the envelope bound failed"
        )
