"""Normalisers for the Bingham distribution: ``log N(z)`` and the sampler's ``b(z)``."""

from bpp.normalizers.base import Normalizer
from bpp.normalizers.exact import ExactNormalizer, log_normalizer, second_moments
from bpp.normalizers.mlp import MLPNormalizer, load_shipped_normalizer, paper_mlp
from bpp.normalizers.paper_mlp import PaperMLPNormalizer, load_paper_normalizer

__all__ = [
    "ExactNormalizer",
    "MLPNormalizer",
    "Normalizer",
    "PaperMLPNormalizer",
    "load_paper_normalizer",
    "load_shipped_normalizer",
    "log_normalizer",
    "paper_mlp",
    "second_moments",
]
