"""What a Bingham distribution needs from a normaliser.

Three implementations exist: the exact one (:mod:`bpp.normalizers.exact`, the
default) and two learned approximations kept for ablations: a paper-style net
fitted to ``log N`` (:class:`bpp.normalizers.mlp.MLPNormalizer`) and the
paper's own design, a net regressing ``N``
(:class:`bpp.normalizers.paper_mlp.PaperMLPNormalizer`).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor


@runtime_checkable
class Normalizer(Protocol):
    """Supplies ``log N(z)`` and the sampler's envelope constant ``b(z)``.

    ``z`` has shape ``(..., 3)`` with entries ``<= 0`` (the fourth dispersion is 0).
    Both methods return shape ``(...,)`` and must be differentiable in ``z``
    where the method is exact (``log_normalizer``).
    """

    def log_normalizer(self, z: Tensor) -> Tensor: ...

    def envelope_b(self, z: Tensor) -> Tensor: ...
