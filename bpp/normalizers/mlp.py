"""The paper's learned normaliser, kept for ablations: :class:`MLPNormalizer`.

The original BPP work fitted two small MLPs (3 -> 64 -> 64 -> 1, tanh) to
``scipy.integrate.tplquad`` data over ``Z in [-500, 0]^3``: one for the
normalising constant ``N(Z)`` and one for the sampler's envelope constant
``b(Z)``. This module has the same architecture, trained by
``scripts/train_mlp_normalizer.py`` on the exact values
(:func:`bpp.normalizers.exact.log_normalizer`,
:func:`bpp.distributions.kent.optimal_envelope_b`), and ships the weights as
``mlp_normalizer.safetensors`` (read with safetensors, never pickle).

**What each net predicts.**

* ``log N``, not ``N``: over the range ``N`` spans more than four orders of
  magnitude (``2 pi^2 ~ 19.7`` at 0, ``1.0e-3`` at ``(-500, -500, -500)``), so a
  squared error on ``N`` ignores the concentrated end, which is where policies
  live. We fit the standardised ``log N`` instead; ``log N`` is also what
  ``log_prob`` and the entropy use. The output is
  ``log N = mean + std * net(x)`` with the training set's ``mean, std``.
* ``b`` through ``b = 4 sigmoid(net(x))``, which keeps ``0 < b < 4``. Every such
  ``b`` gives a valid envelope (docs/design.md), so an inexact ``b`` costs only
  acceptance rate, never correctness.

**Inputs.** ``z`` sorted ascending (``N`` is symmetric in its arguments, so
the net learns one ordered chamber), scaled by the paper's range:
``x = 2 z / 500 + 1 in [-1, 1]^3``. That linear input is the paper's, and it
is where most of the remaining error comes from: ``log N`` bends sharply
within ``|z_i| ~ 1`` of 0, a sliver of width 0.004 in ``x``. (In development
runs of 12k steps each, the input ``log1p(-z)`` instead of ``z`` cut the max
error on the uniform set about twentyfold, 0.67 -> 0.031; we keep the paper's input so that
the ablation measures the paper's design.) Outside ``[-500, 0]^3`` the net
would extrapolate, so it refuses (``ValueError``).

**Accuracy (measured by the training script on 100k fresh points per set; its
table is stored in the weights file's metadata).** ``z`` uniform on
``[-500, 0]^3``: |error in log N| median 0.0065, p99 0.17, max 0.33; on the
log-uniform set (``|z_i|`` in ``[1e-3, 500]``) median 0.030, p99 0.19, max 0.38;
``log N(0)`` is off by 0.040. The learned ``b`` keeps the sampler's acceptance
rate at >= 0.92 (uniform set) and >= 0.86 (log-uniform set) of the optimal
``b``'s, median 1.00. For comparison docs/design.md measured the paper's own net
(predicting ``N``) at median 0.12, max 1.1; :mod:`bpp.normalizers.paper_mlp`
reproduces that design.

Gradients of ``log N`` come from autograd through the net, so they are the
net's, not the exact second moments: that, with the error above, is the
approximation the ablation measures.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch import Tensor, nn

__all__ = [
    "SHIPPED_WEIGHTS",
    "Z_RANGE",
    "MLPNormalizer",
    "apply_mlp",
    "load_shipped_normalizer",
    "mlp_features",
    "paper_mlp",
]

#: The weights trained by ``scripts/train_mlp_normalizer.py``.
SHIPPED_WEIGHTS = Path(__file__).with_name("mlp_normalizer.safetensors")
#: The trained range: every ``z_i`` in ``[-Z_RANGE, 0]`` (the paper's).
Z_RANGE = 500.0
#: Slack on the range check, so that ``z`` capped at exactly ``-z_max`` in float32 passes.
_RANGE_SLACK = 1e-4


def paper_mlp() -> nn.Sequential:
    """The paper's architecture, untrained: ``3 -> 64 -> tanh -> 64 -> tanh -> 1``, float32.

    ``benchmarks/normalizer.py`` times it (forward plus backward, batch 256) as
    the speed baseline.
    """
    return nn.Sequential(
        nn.Linear(3, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1)
    )


def mlp_features(z: Tensor) -> Tensor:
    """The nets' input: ``2 sort(z) / Z_RANGE + 1``, shape ``(..., 3)`` in ``[-1, 1]``.

    Raises ``ValueError`` for a wrong shape, non-finite values, or ``z`` outside
    ``[-Z_RANGE, 0]^3``.
    """
    if z.dim() < 1 or z.shape[-1] != 3:
        raise ValueError(f"z must have shape (..., 3), got {tuple(z.shape)}")
    if not bool(torch.isfinite(z).all()):
        raise ValueError("z contains NaN or infinite values")
    if bool((z > _RANGE_SLACK).any()) or bool((z < -Z_RANGE * (1 + _RANGE_SLACK)).any()):
        raise ValueError(
            f"the MLP normaliser is trained on z in [-{Z_RANGE:g}, 0]^3 only; "
            f"got values in [{float(z.min()):.6g}, {float(z.max()):.6g}]"
        )
    z_sorted, _ = torch.sort(z, dim=-1)
    return 2.0 * z_sorted / Z_RANGE + 1.0


def apply_mlp(net: nn.Sequential, x: Tensor) -> Tensor:
    """``net(x)`` in ``x``'s dtype and device, shape ``(...,)`` for a one-output net.

    The (float32) weights are cast to ``x``'s dtype and device on the fly, a
    no-op when they match, so that float64 callers get float64 results.
    """
    out = x
    for layer in net:
        if isinstance(layer, nn.Linear):
            w = layer.weight.to(dtype=x.dtype, device=x.device)
            b = layer.bias.to(dtype=x.dtype, device=x.device)
            out = torch.nn.functional.linear(out, w, b)
        else:
            out = layer(out)
    return out.squeeze(-1)


class MLPNormalizer(nn.Module):
    """The paper's learned ``log N(z)`` and ``b(z)``; a ``bpp.normalizers.base.Normalizer``.

    Args:
        path: a safetensors file as written by ``scripts/train_mlp_normalizer.py``;
            ``None`` loads the shipped weights.

    Both methods take ``z`` of shape ``(..., 3)`` in any order and return ``(...,)``
    in ``z``'s dtype; they are differentiable in ``z`` (through the nets).
    """

    log_n_mean: Tensor
    log_n_std: Tensor

    def __init__(self, path: str | Path | None = None) -> None:
        super().__init__()
        self.log_n_net = paper_mlp()
        self.b_net = paper_mlp()
        self.register_buffer("log_n_mean", torch.zeros(()))
        self.register_buffer("log_n_std", torch.ones(()))
        self.load_state_dict(load_file(str(SHIPPED_WEIGHTS if path is None else path)))
        self.requires_grad_(False)
        self.eval()

    def _run(self, net: nn.Sequential, z: Tensor) -> Tensor:
        return apply_mlp(net, mlp_features(z))

    def log_normalizer(self, z: Tensor) -> Tensor:
        """``log N(z) ~ mean + std * net(x)``, shape ``(...,)``."""
        mean = self.log_n_mean.to(dtype=z.dtype, device=z.device)
        std = self.log_n_std.to(dtype=z.dtype, device=z.device)
        return mean + std * self._run(self.log_n_net, z)

    def envelope_b(self, z: Tensor) -> Tensor:
        """``b(z) ~ 4 sigmoid(net(x))`` in ``(0, 4)``, shape ``(...,)``."""
        return 4.0 * torch.sigmoid(self._run(self.b_net, z))


@functools.cache
def load_shipped_normalizer() -> MLPNormalizer:
    """One shared, read-only :class:`MLPNormalizer` with the shipped weights (loaded once)."""
    return MLPNormalizer()
