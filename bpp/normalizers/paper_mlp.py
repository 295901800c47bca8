"""The paper's normaliser as the paper describes it: :class:`PaperMLPNormalizer`.

The original BPP work approximated the Bingham normalising constant by a
3 -> 64 -> 64 -> 1 tanh network (:func:`bpp.normalizers.mlp.paper_mlp`) that
regresses ``N(Z)`` itself, fitted to numerical integrals over the paper's
range ``Z in [-500, 0]^3``. This class is that design, for the ablation
"exact normaliser against the paper's": unlike
:class:`bpp.normalizers.mlp.MLPNormalizer`, which fits the standardised
``log N``, the net here is trained by ``scripts/train_paper_mlp_normalizer.py``
with a squared error on ``N`` over ``Z`` uniform on the range, as the paper's
data were, and ``log N`` is the log of its output::

    x = 2 sort(z) / 500 + 1,      N_hat = net(x),      log N = log(max(N_hat, N_FLOOR))

Over the range ``N`` falls from ``2 pi^2 ~ 19.7`` (at ``z = 0``) to about
``1.0e-3`` (at ``(-500, -500, -500)``), and most of the cube sits near the
low end, so an absolute error that is small for the fit is a large relative
one there: that is where the paper's median error of about 0.1 in ``log N``
comes from, and what this class reproduces. ``N_FLOOR`` (a tenth of the
smallest ``N`` on the range) only guards the logarithm should the net
predict ``N <= 0``; where it binds, the gradient in ``z`` is zero.

The sampler's envelope constant ``b`` is the exact optimum
(:func:`bpp.distributions.kent.optimal_envelope_b`): ``b`` only sets the
acceptance rate of an exact sampler, never its distribution, so the ablation
isolates the normaliser. The weights ship as ``paper_mlp_normalizer.safetensors``
(read with safetensors, never pickle); their measured error against the exact
normaliser is in the file's metadata and in benchmarks/README.md.

Gradients of ``log N`` (the policy's entropy and its second moments) come from
autograd through the net: ``d log N / dz = (d N_hat / dz) / N_hat``.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch import Tensor, nn

from bpp.normalizers.mlp import apply_mlp, mlp_features, paper_mlp

__all__ = [
    "N_FLOOR",
    "PAPER_WEIGHTS",
    "PaperMLPNormalizer",
    "load_paper_normalizer",
]

#: The weights trained by ``scripts/train_paper_mlp_normalizer.py``.
PAPER_WEIGHTS = Path(__file__).with_name("paper_mlp_normalizer.safetensors")
#: Lower bound on the predicted ``N`` before its logarithm is taken.
N_FLOOR = 1e-4


class PaperMLPNormalizer(nn.Module):
    """``log N(z) = log net(x)``, the paper's MLP; a ``bpp.normalizers.base.Normalizer``.

    Args:
        path: a safetensors file as written by
            ``scripts/train_paper_mlp_normalizer.py`` (key prefix ``n_net.``);
            ``None`` loads the shipped weights.

    ``log_normalizer`` takes ``z`` of shape ``(..., 3)`` in any order, every
    entry in ``[-500, 0]`` (else ``ValueError``), and returns ``(...,)`` in
    ``z``'s dtype, differentiable in ``z``. ``envelope_b`` is the exact optimum.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        super().__init__()
        self.n_net = paper_mlp()
        self.load_state_dict(load_file(str(PAPER_WEIGHTS if path is None else path)))
        self.requires_grad_(False)
        self.eval()

    def normalizer(self, z: Tensor) -> Tensor:
        """The net's ``N(z)`` itself (may be <= 0 in principle), shape ``(...,)``."""
        return apply_mlp(self.n_net, mlp_features(z))

    def log_normalizer(self, z: Tensor) -> Tensor:
        """``log max(N_hat(z), N_FLOOR)``, shape ``(...,)``."""
        return torch.log(self.normalizer(z).clamp_min(N_FLOOR))

    def envelope_b(self, z: Tensor) -> Tensor:
        """The exact optimal ``b(z)`` in ``[1, 4]`` (not learned), shape ``(...,)``."""
        # Imported here: bpp.distributions imports this package.
        from bpp.distributions.kent import optimal_envelope_b

        return optimal_envelope_b(z)


@functools.cache
def load_paper_normalizer() -> PaperMLPNormalizer:
    """One shared, read-only :class:`PaperMLPNormalizer` with the shipped weights."""
    return PaperMLPNormalizer()
