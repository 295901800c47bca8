r"""The Bingham distribution on unit quaternions (S^3).

.. math::

    p(x) = \frac{1}{N(z)} \exp\Big(\sum_{i=1}^{3} z_i (m_i^\top x)^2\Big),
    \qquad x \in S^3,

against the surface measure of S^3 (total area ``2 pi^2``), with ``M =
[m1 m2 m3 m4]`` orthogonal and ``z1 <= z2 <= z3 <= 0``. The fourth column
``m4`` has dispersion 0 and is the mode. ``p(x) = p(-x)``: q and -q are the
same rotation. ``z = 0`` is the uniform distribution.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.distributions import Distribution, constraints

from bpp.distributions import kent
from bpp.normalizers.base import Normalizer
from bpp.normalizers.exact import ExactNormalizer, log_normalizer_and_moments

__all__ = [
    "FRAMES",
    "RESTORING_WEIGHT",
    "Z_BOUNDS",
    "Bingham",
    "bingham_kl",
    "frame_from_vectors",
    "gram_schmidt",
    "polar_factor",
    "vector_to_parameters",
]

#: Default cap on |z_i| in the paper's 19-vector transform.
Z_MAX = 500.0
#: How the cap on |z| is applied (see :func:`vector_to_parameters`).
Z_BOUNDS = ("clamp", "restoring")
#: Maps from the 16 frame numbers to the orthogonal M (see :func:`frame_from_vectors`).
FRAMES = ("gram_schmidt", "polar")
#: Weight ``w`` of the restoring bound's penalty ``w * excess^2`` (per row, batch mean).
RESTORING_WEIGHT = 1.0
#: A sample or batch shape, as ``torch.distributions.Distribution`` takes it.
Shape = torch.Size | list[int] | tuple[int, ...]


class _UnitQuaternion(constraints.Constraint):
    event_dim = 1

    def check(self, value: Tensor) -> Tensor:
        tol = 1e-4 if value.dtype == torch.float32 else 1e-8
        return (value.norm(dim=-1) - 1.0).abs() < tol


unit_quaternion = _UnitQuaternion()


def gram_schmidt(vectors: Tensor, eps: float = 1e-12) -> Tensor:
    """Classical Gram–Schmidt of four 4-vectors ``(..., 4, 4)`` (rows) into the columns of M.

    Row ``k`` of ``vectors`` becomes column ``k`` of the returned orthogonal
    matrix: ``u_k = normalise(a_k - sum_{j<k} (a_k . u_j) u_j)``. Norms are
    floored at ``eps`` so that degenerate input cannot produce NaN (validation
    then reports the non-orthogonal result).

    A second projection pass (zero in exact arithmetic) restores orthogonality
    lost to rounding: one float32 pass leaves ``max |M^T M - I| > 1e-4`` for
    about 0.2 % of standard-normal inputs (nearly dependent rows), two passes
    stay below 1e-6 ("twice is enough", Giraud et al. 2005).
    """
    columns: list[Tensor] = []
    for k in range(4):
        a = vectors[..., k, :]
        u = a
        for q in columns:
            u = u - (a * q).sum(-1, keepdim=True) * q
        for q in columns:
            u = u - (u * q).sum(-1, keepdim=True) * q
        columns.append(u / u.norm(dim=-1, keepdim=True).clamp_min(eps))
    return torch.stack(columns, dim=-1)


class _PolarFactor(torch.autograd.Function):
    """The orthogonal polar factor ``U = W V^T`` of ``X = W S V^T`` with a tie-safe backward.

    Autograd through ``torch.linalg.svd`` divides by ``s_i^2 - s_j^2``, which is
    infinite where singular values tie (an orthogonal ``X`` ties all four).
    ``U`` itself only depends on ``1 / (s_i + s_j)``: with ``dX = W^T dX V``,
    ``W^T dU V = (dX - dX^T) / (s_i + s_j)``, so for an upstream gradient
    ``G`` the gradient in ``X`` is ``W [(K - K^T) / (s_i + s_j)] V^T`` with
    ``K = W^T G V``.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        w, s, vh = torch.linalg.svd(x)
        ctx.save_for_backward(w, s, vh)
        return w @ vh

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        w, s, vh = ctx.saved_tensors
        k = w.transpose(-1, -2) @ grad @ vh.transpose(-1, -2)
        tiny = torch.finfo(s.dtype).tiny
        inv = 1.0 / (s[..., :, None] + s[..., None, :]).clamp_min(tiny)
        return w @ ((k - k.transpose(-1, -2)) * inv) @ vh


def polar_factor(x: Tensor) -> Tensor:
    """The orthogonal matrix nearest to ``x`` ``(..., n, n)`` in Frobenius norm: ``W V^T``.

    The solution of the orthogonal Procrustes problem, ``argmin_{U^T U = I} |U - x|_F``,
    from the SVD ``x = W S V^T``; differentiable wherever at most one singular
    value is zero, ties included (:class:`_PolarFactor`). Its determinant is
    the sign of ``det x``; the special-orthogonal solution would negate the
    last column where that is negative, which a Bingham density does not see
    (each column enters squared) and which would make the mode's sign jump.
    """
    return _PolarFactor.apply(x)


def frame_from_vectors(vectors: Tensor, frame: str = "gram_schmidt", offset: float = 0.0) -> Tensor:
    """The orthogonal ``M`` ``(..., 4, 4)`` from four 4-vectors ``(..., 4, 4)`` (rows).

    The input is ``A = vectors + offset * I``: ``offset = 1`` starts the frame
    at unit scale whatever the network's output scale (PPO's output layer is
    initialised with gain 0.01, and both maps below are scale-free, so their
    sensitivity to the raw output is ``1 / |A|``: 100 times larger at 0.01).

    * ``"gram_schmidt"`` (the paper's map): :func:`gram_schmidt`, row ``k`` of
      ``A`` becomes column ``k`` of ``M`` after removing its parts along the
      earlier ones.
    * ``"polar"``: ``M = polar_factor(A^T)``, the orthogonal matrix nearest to
      ``A^T``, which treats the four vectors alike.

    Both return ``A^T`` itself when the rows of ``A`` are orthonormal, so
    they give the same distribution for the same M.
    """
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {', '.join(FRAMES)}, got {frame!r}")
    if not (isinstance(offset, int | float) and math.isfinite(offset)):
        raise ValueError(f"frame offset must be a finite number, got {offset!r}")
    if offset != 0.0:
        vectors = vectors + offset * torch.eye(4, dtype=vectors.dtype, device=vectors.device)
    if frame == "gram_schmidt":
        return gram_schmidt(vectors)
    return polar_factor(vectors.transpose(-1, -2))


class _RestoringCap(torch.autograd.Function):
    """``min(d, 0)`` in value; backward: the gradient unchanged, plus ``2 w relu(d) / rows``.

    ``d`` ``(..., 3)`` is ``log |z| - log z_max`` before the cap. The added term
    is the gradient of the penalty ``w * mean_rows(sum_j relu(d_j)^2)``, which
    pulls an output beyond the cap back to it; the penalty is not part of any
    loss's value.
    """

    @staticmethod
    def forward(ctx, d: Tensor, weight: float) -> Tensor:
        excess = d.clamp(min=0.0)
        ctx.save_for_backward(excess)
        ctx.weight = weight
        return d - excess

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        (excess,) = ctx.saved_tensors
        rows = max(1, excess.numel() // 3)
        return grad + (2.0 * ctx.weight / rows) * excess, None


def _dispersions(v: Tensor, z_max: float, z_bound: str) -> Tensor:
    """``z`` ``(..., 3)`` ascending from ``v[..., :3]`` (see :func:`vector_to_parameters`)."""
    if z_bound == "clamp":
        # Clamp before exp: an overflowed exp would turn the cap's zero gradient into NaN.
        e = torch.exp(v[..., :3].clamp(max=math.log(z_max)))
        c = torch.cumsum(e, dim=-1)  # (e0, e0+e1, e0+e1+e2)
        return (-c.flip(-1)).clamp(min=-z_max)
    if z_bound != "restoring":
        raise ValueError(f"z_bound must be one of {', '.join(Z_BOUNDS)}, got {z_bound!r}")
    # log(e0), log(e0+e1), log(e0+e1+e2) without overflow, relative to the cap.
    d = torch.logcumsumexp(v[..., :3], dim=-1) - math.log(z_max)
    # exp(min(d, 0)) <= 1 exactly, so |z| <= z_max exactly.
    magnitude = z_max * torch.exp(_RestoringCap.apply(d, RESTORING_WEIGHT))
    return -magnitude.flip(-1)


def vector_to_parameters(
    v: Tensor,
    z_max: float = Z_MAX,
    mode_first: bool = False,
    z_bound: str = "clamp",
    frame: str = "gram_schmidt",
    frame_offset: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """The paper's 19-vector ``v`` to ``(M (..., 4, 4), z (..., 3))``.

    ``z_(i) = -sum_{k<=i} exp(v_k)``, written in ascending order
    ``z = (-(e^v0 + e^v1 + e^v2), -(e^v0 + e^v1), -e^v0)``, each capped at
    ``-z_max``. ``z_bound`` says how:

    * ``"clamp"`` (the paper's): ``max(z, -z_max)``, whose gradient is zero
      beyond the cap. A policy whose dispersions reach it gets no gradient
      in them from any loss, the entropy term included, until its network
      drifts back.
    * ``"restoring"``: the same values, but the gradient passes the cap as
      if it were not there (in ``log |z|``), and an output beyond the cap is
      pulled back to it by the gradient of the penalty
      ``RESTORING_WEIGHT * mean_rows(sum_j relu(log(|z_j| / z_max))^2)`` over
      the cumulative sums (added in the backward only; no loss's value
      changes). At the cap a loss still moves ``z``: SAC's entropy term
      lowers ``|z|`` while the entropy is below its target.

    ``v[3:19]`` are four 4-vectors that :func:`frame_from_vectors` turns into
    M (``frame``, ``frame_offset``); with the paper's Gram–Schmidt they
    become the columns of M in order, so the mode ``m4`` is the part of
    ``v[15:19]`` orthogonal to the first three: a function of all twelve of
    their numbers, with ``v[15:19]`` choosing only its sign.

    ``mode_first=True`` reverses the columns instead: the first vector
    becomes the mode, ``m4 = v[3:7] / |v[3:7]|`` (the map GPP's mode has),
    and the dispersion axes ``m3, m2, m1`` are the later vectors' residuals.
    """
    if v.shape[-1] != 19:
        raise ValueError(f"Bingham.from_vector expects a (..., 19) tensor, got {tuple(v.shape)}")
    if z_max <= 0:
        raise ValueError(f"z_max must be positive, got {z_max}")
    z = _dispersions(v, z_max, z_bound)
    M = frame_from_vectors(v[..., 3:].reshape(*v.shape[:-1], 4, 4), frame, frame_offset)
    return (M.flip(-1) if mode_first else M), z


def _resolve_normalizer(normalizer: str | Normalizer) -> Normalizer:
    if isinstance(normalizer, str):
        if normalizer == "exact":
            return ExactNormalizer()
        if normalizer == "mlp":
            from bpp.normalizers.mlp import load_shipped_normalizer

            return load_shipped_normalizer()
        if normalizer == "paper_mlp":
            from bpp.normalizers.paper_mlp import load_paper_normalizer

            return load_paper_normalizer()
    if not isinstance(normalizer, Normalizer):
        raise ValueError(
            f"normalizer must be 'exact', 'mlp', 'paper_mlp' or a Normalizer, got {normalizer!r}"
        )
    return normalizer


class Bingham(Distribution):
    r"""Bingham distribution ``Bingham(M, z)`` over unit quaternions ``(w, x, y, z)``.

    Args:
        M: ``(..., 4, 4)`` orthogonal matrix whose columns are the directions
            ``m1..m4``; ``m4`` is the mode.
        z: ``(..., 3)`` dispersions of ``m1..m3``, with ``z1 <= z2 <= z3 <= 0``.
        validate_args: check the constraints (orthogonality, order, sign,
            finiteness, shapes); ``ValueError`` names the problem.
        normalizer: ``"exact"`` (default), ``"mlp"`` (a paper-style net fitted
            to log N), ``"paper_mlp"`` (the paper's own design, a net regressing
            N; both for ablations) or any
            :class:`~bpp.normalizers.base.Normalizer`.

    Batch shape is the broadcast of ``M.shape[:-2]`` and ``z.shape[:-1]``;
    the event shape is ``(4,)``.

    Gradients of samples. ``rsample`` is exactly reparameterised in ``M``
    (``x = M w``). For ``z`` it rebuilds ``w`` from the accepted standard
    normals ``eps`` of Kent's sampler, ``w = y/|y|``, ``y_i = eps_i / sqrt(1 -
    2 z_i / b)`` (``b`` held constant), and differentiates that: the pathwise
    gradient of the angular central Gaussian proposal. Alone it is biased,
    because which proposal is accepted depends on ``z`` too.
    :meth:`rsample_with_score` also returns the score that removes the bias
    (Naesseth et al. 2017, reparameterisation through acceptance-rejection):
    for any per-sample objective ``f``,

    .. math::

        \nabla_z E[f(x)] = E[\nabla_z f(x)]
            + E[(f(x) - c)\, \nabla_z \log(q(w) / r(w))],

    where ``x`` and ``w`` are differentiated along ``w(eps, z)``, ``q`` is
    the Bingham and ``r`` the proposal density in the eigenbasis
    (:func:`~bpp.distributions.kent.log_density_ratio`) and ``c`` is any
    baseline independent of the sample. ``M`` needs no correction: ``q`` and
    ``r`` do not depend on it. :func:`~bpp.distributions.base.score_corrected_mean`
    forms the surrogate loss.

    ``validate_args=False`` skips every check and the host synchronisations
    they cost (the policy heads build their distributions so). A
    distribution from :meth:`from_vector` knows ``|z| <= z_max`` and then
    evaluates a float32 ``log N`` without any synchronisation (for ``z_max
    <= 1000``); the torch sampler synchronises once per call.
    """

    arg_constraints = {}  # noqa: RUF012 -- validated by hand below, with clearer messages
    support = unit_quaternion
    has_rsample = True

    def __init__(
        self,
        M: Tensor,
        z: Tensor,
        validate_args: bool | None = None,
        normalizer: str | Normalizer = "exact",
    ) -> None:
        if not isinstance(M, Tensor) or M.shape[-2:] != (4, 4):
            raise ValueError(f"M must be a (..., 4, 4) tensor, got {getattr(M, 'shape', M)}")
        if not isinstance(z, Tensor) or z.shape[-1:] != (3,):
            raise ValueError(f"z must be a (..., 3) tensor, got {getattr(z, 'shape', z)}")
        try:
            batch_shape = torch.broadcast_shapes(M.shape[:-2], z.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"M batch shape {tuple(M.shape[:-2])} and z batch shape {tuple(z.shape[:-1])} "
                "do not broadcast"
            ) from err
        self.M = M.expand(*batch_shape, 4, 4)
        self.z = z.expand(*batch_shape, 3)
        self.normalizer = _resolve_normalizer(normalizer)
        # A known bound on |z| (from_vector's cap) lets log N skip its range check.
        self._z_bound: float | None = None
        self._log_normalizer: Tensor | None = None
        self._second_moments: Tensor | None = None
        super().__init__(batch_shape, torch.Size([4]), validate_args=False)
        self._validate_args = (
            Distribution._validate_args if validate_args is None else bool(validate_args)
        )
        if self._validate_args:
            self._validate_parameters()

    def _validate_parameters(self) -> None:
        M, z = self.M.detach(), self.z.detach()
        if not (M.is_floating_point() and z.is_floating_point()):
            raise ValueError("M and z must be floating-point tensors")
        if not bool(torch.isfinite(M).all()):
            raise ValueError("M contains NaN or infinite values")
        if not bool(torch.isfinite(z).all()):
            raise ValueError("z contains NaN or infinite values")
        if bool((z > 0).any()):
            raise ValueError("z must be <= 0: the mode m4 carries dispersion 0")
        if bool((z[..., 1:] < z[..., :-1]).any()):
            raise ValueError("z must be sorted ascending: z1 <= z2 <= z3 <= 0")
        tol = 1e-4 if M.dtype == torch.float32 else 1e-9
        eye = torch.eye(4, dtype=M.dtype, device=M.device)
        err = (M.transpose(-1, -2) @ M - eye).abs().amax()
        if float(err) > tol:
            raise ValueError(f"M must be orthogonal: max |M^T M - I| = {float(err):.2e} > {tol}")

    @classmethod
    def from_vector(
        cls,
        v: Tensor,
        z_max: float = Z_MAX,
        validate_args: bool | None = None,
        normalizer: str | Normalizer = "exact",
        mode_first: bool = False,
        z_bound: str = "clamp",
        frame: str = "gram_schmidt",
        frame_offset: float = 0.0,
    ) -> Bingham:
        """Build from the paper's 19-vector (see :func:`vector_to_parameters`)."""
        validate = Distribution._validate_args if validate_args is None else bool(validate_args)
        if validate and not bool(torch.isfinite(v).all()):
            raise ValueError("the 19-vector contains NaN or infinite values")
        M, z = vector_to_parameters(v, z_max, mode_first, z_bound, frame, frame_offset)
        dist = cls(M, z, validate_args=validate, normalizer=normalizer)
        dist._z_bound = float(z_max)
        return dist

    # ------------------------------------------------------------------ moments
    @property
    def log_normalizer(self) -> Tensor:
        """``log N(z)``, shape ``batch_shape``."""
        if self._log_normalizer is None:
            if isinstance(self.normalizer, ExactNormalizer):
                return self._exact_moments()[0]
            self._log_normalizer = self.normalizer.log_normalizer(self.z)
        return self._log_normalizer

    def _exact_moments(self) -> tuple[Tensor, Tensor]:
        """Computes, caches and returns ``(log N, second moments)``, exactly."""
        # One exact evaluation gives both; keep the moments for the entropy.
        log_n, moments = log_normalizer_and_moments(self.z, bound=self._z_bound)
        self._log_normalizer, self._second_moments = log_n, moments
        return log_n, moments

    def _exact_log_normalizer(self) -> Tensor:
        """The exact ``log N``, whatever the normaliser (the sampler's distribution's)."""
        if isinstance(self.normalizer, ExactNormalizer):
            return self.log_normalizer
        return log_normalizer_and_moments(self.z, bound=self._z_bound)[0]

    @property
    def second_moments(self) -> Tensor:
        """``E[(m_i . x)^2]``, ``i = 1..3``, shape ``batch_shape + (3,)``; equals ``d log N/dz``."""
        if self._second_moments is None:
            if isinstance(self.normalizer, ExactNormalizer):
                return self._exact_moments()[1]
            z = self.z if self.z.requires_grad else self.z.detach().requires_grad_(True)
            with torch.enable_grad():
                log_n = self.normalizer.log_normalizer(z)
                (grad,) = torch.autograd.grad(log_n.sum(), z, create_graph=True)
            self._second_moments = grad
        return self._second_moments

    @property
    def moment_matrix(self) -> Tensor:
        """``E[x x^T] = M diag(m1, m2, m3, 1 - m1 - m2 - m3) M^T``, shape ``batch + (4, 4)``."""
        m = self.second_moments
        d = torch.cat([m, 1.0 - m.sum(-1, keepdim=True)], dim=-1)
        return (self.M * d[..., None, :]) @ self.M.transpose(-1, -2)

    @property
    def mode(self) -> Tensor:
        """The mode ``m4`` (one of the antipodal pair), shape ``batch_shape + (4,)``."""
        return self.M[..., :, 3]

    @property
    def mean(self) -> Tensor:
        """Zero: the density is antipodally symmetric. Use :attr:`mode` or :attr:`moment_matrix`."""
        return self.z.new_zeros(*self.batch_shape, 4)

    def entropy(self) -> Tensor:
        """``H = log N - sum_i z_i E[(m_i . x)^2]``, differentiable in ``z``."""
        return self.log_normalizer - (self.z * self.second_moments).sum(-1)

    def log_prob(self, value: Tensor) -> Tensor:
        """``sum_i z_i (m_i . x)^2 - log N(z)``; ``value`` is ``(..., 4)`` unit quaternions."""
        if self._validate_args:
            if value.shape[-1:] != (4,):
                raise ValueError(f"value must have shape (..., 4), got {tuple(value.shape)}")
            if not bool(unit_quaternion.check(value).all()):
                raise ValueError("value must be unit quaternions (|x| = 1)")
        proj = (value[..., None, :] @ self.M)[..., 0, :3]
        return (self.z * proj * proj).sum(-1) - self.log_normalizer

    # ---------------------------------------------------------------- sampling
    @property
    def envelope_b(self) -> Tensor:
        """The sampler's envelope constant ``b`` (optimal for the exact normaliser)."""
        return self.normalizer.envelope_b(self.z.detach())

    @property
    def acceptance_rate(self) -> Tensor:
        """Exact expected acceptance probability of one Kent proposal, ``batch_shape``."""
        with torch.no_grad():
            z = self.z.detach()
            return kent.acceptance_rate(z, ExactNormalizer().log_normalizer(z), self.envelope_b)

    def rsample(self, sample_shape: Shape = ()) -> Tensor:
        """Samples ``sample_shape + batch_shape + (4,)`` with the pathwise gradient (class doc)."""
        return self._rsample(sample_shape, score=False)[0]

    def rsample_with_score(self, sample_shape: Shape = ()) -> tuple[Tensor, Tensor]:
        """Samples as :meth:`rsample` and their score, ``sample_shape + batch_shape``.

        The score is ``s - s.detach()`` with ``s = log(q(w) / r(w))`` of each
        accepted proposal: zero in value, its gradient that of ``s`` in ``z``
        (along ``w(eps, z)``). Adding ``(f - c).detach() * score`` to a
        per-sample objective ``f`` makes the gradient of its mean unbiased
        (class docstring). The score uses the exact ``log N`` whatever the
        normaliser: the sampler is exact, so its distribution's is the one
        that counts.
        """
        x, _, score = self._rsample(sample_shape, score=True)
        return x, score

    def sample(self, sample_shape: Shape = ()) -> Tensor:
        """Samples without gradient, ``sample_shape + batch_shape + (4,)``."""
        with torch.no_grad():
            return self._rsample(sample_shape, score=False)[0]

    def sample_with_proposal_counts(self, sample_shape: Shape = ()) -> tuple[Tensor, Tensor]:
        """Samples (no gradient) and how many Kent proposals each one took (``>= 1``)."""
        with torch.no_grad():
            x, proposals, _ = self._rsample(sample_shape, score=False)
            return x, proposals

    def _rsample(self, sample_shape: Shape, score: bool) -> tuple[Tensor, Tensor, Tensor]:
        """``(x, proposal counts, score)``; the score is zeros unless asked for and needed."""
        shape = self._extended_shape(sample_shape)
        z = self.z.expand(*shape[:-1], 3).reshape(-1, 3)
        b = self.envelope_b.clamp(min=1e-6, max=4.0).to(z.dtype).expand(shape[:-1]).reshape(-1)
        M = self.M.expand(*shape[:-1], 4, 4).reshape(-1, 4, 4)
        x, eps, proposals = kent.sample(z.detach(), b, M.detach())
        log_ratio = None
        if torch.is_grad_enabled() and (z.requires_grad or M.requires_grad):
            # Rebuild x = M w from the accepted noise, differentiably (class docstring).
            w = kent.propose_directions(eps, z, b)
            x = kent.rotate(M, w)
            if score and z.requires_grad:
                log_n = self._exact_log_normalizer().expand(shape[:-1]).reshape(-1)
                log_ratio = kent.log_density_ratio(w, z, b, log_n)
        out = log_ratio - log_ratio.detach() if log_ratio is not None else z.new_zeros(z.shape[0])
        return x.reshape(shape), proposals.reshape(shape[:-1]), out.reshape(shape[:-1])

    def expand(self, batch_shape: Shape, _instance=None) -> Bingham:
        batch_shape = torch.Size(batch_shape)
        new = Bingham(
            self.M.expand(*batch_shape, 4, 4),
            self.z.expand(*batch_shape, 3),
            validate_args=False,
            normalizer=self.normalizer,
        )
        new._z_bound = self._z_bound
        return new


def bingham_kl(p: Bingham, q: Bingham, frame_only: bool = False) -> Tensor:
    r"""The exact ``KL(p || q)``, shape the broadcast batch shape.

    .. math::

        KL = \sum_i z^p_i E_p[(m^p_i \cdot x)^2] - \log N(z^p)
             - \sum_i z^q_i\, {m^q_i}^\top S_p\, m^q_i + \log N(z^q),

    with ``S_p = E_p[x x^T]`` (:attr:`Bingham.moment_matrix`). ``frame_only``
    gives the part of it that the frame's change alone makes: ``KL(p ||
    Bingham(M^q, z^p))``, which is zero when ``M^q = M^p`` (up to the columns'
    signs). Both use the exact normaliser and moments.
    """
    exact = ExactNormalizer()
    p_exact = Bingham(p.M, p.z, validate_args=False, normalizer=exact)
    z_q = p.z if frame_only else q.z
    moments = p_exact.second_moments
    proj = (q.M[..., :, :3] * (p_exact.moment_matrix @ q.M[..., :, :3])).sum(-2)
    kl = (p.z * moments).sum(-1) - p_exact.log_normalizer - (z_q * proj).sum(-1)
    if frame_only:
        return kl + p_exact.log_normalizer
    return kl + Bingham(q.M, q.z, validate_args=False, normalizer=exact).log_normalizer
