"""Networks shared by SAC and PPO.

Every network is an *encoder* (observation -> feature vector, shape
``(B, features_dim)``) followed by an MLP. Two encoders exist:

- :class:`FlattenEncoder` for state observations (no parameters, like
  Stable-Baselines3's ``FlattenExtractor``);
- :class:`PointNetEncoder`, the paper's encoder for Wahba: per-point 1x1
  convolutions ``6 -> 64 -> 128 -> 1024``, a max-pool over points, then a head
  ``1024 -> 256 -> 128 -> features``, all with PReLU.

:class:`EnsembleMLP` evaluates ``n`` independent MLPs of one shape in a single
batched matmul per layer (SAC's twin critics). For SAC's two uses of its
critics, the squared-error loss with its parameter gradients and the minimum
over members with its gradient with respect to the action, it has fused
methods that run on the C++ kernel ``bpp/kernels/ensemble_mlp.cpp`` where it
is available and on autograd otherwise.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from bpp import kernels

Activation = Literal["relu", "tanh", "elu", "prelu", "gelu"]


def make_activation(name: Activation, inplace: bool = False) -> nn.Module:
    """A fresh activation module by name (PReLU has a learnable slope, so never share it).

    ``inplace`` makes ReLU overwrite its input, which is safe right after a
    linear layer (whose backward does not need its output) and saves one
    activation-sized write per layer; the other activations ignore it.
    """
    table = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "prelu": nn.PReLU, "gelu": nn.GELU}
    if name not in table:
        raise ValueError(f"unknown activation {name!r}; allowed: {sorted(table)}")
    return nn.ReLU(inplace=True) if name == "relu" and inplace else table[name]()


class MLP(nn.Sequential):
    """``Linear -> act -> ... -> Linear``: ``(..., in_dim) -> (..., out_dim)``.

    The last layer has no activation. ``hidden=()`` gives one Linear layer.
    Layers use PyTorch's default initialisation (as SB3's SAC does); PPO
    re-initialises orthogonally.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int] = (256, 256),
        activation: Activation = "relu",
    ) -> None:
        if in_dim < 1 or out_dim < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"MLP sizes must be >= 1, got {in_dim=}, {out_dim=}, {hidden=}")
        layers: list[nn.Module] = []
        widths = [in_dim, *hidden]
        for a, b in itertools.pairwise(widths):
            layers += [nn.Linear(a, b), make_activation(activation, inplace=True)]
        layers.append(nn.Linear(widths[-1], out_dim))
        super().__init__(*layers)
        self.in_dim, self.out_dim = in_dim, out_dim


def set_grads(loss: Tensor, params: Sequence[Tensor]) -> None:
    """Set each ``p.grad`` to ``d loss / d p``, replacing what was there.

    ``zero_grad()`` then ``loss.backward()`` in one pass, with gradients for
    ``params`` only (``backward`` would also fill every other leaf).
    """
    for p, g in zip(params, torch.autograd.grad(loss, params), strict=True):
        p.grad = g


class EnsembleMLP(nn.Module):
    """``n_members`` independent MLPs of one shape, evaluated with batched matmuls.

    Weights have shape ``(n, in, out)`` and biases ``(n, 1, out)``; layer ``l``
    computes ``h_{l+1} = act(h_l @ W_l + b_l)`` for all members at once with
    :func:`torch.baddbmm`. Input ``(B, in)`` is shared by all members, input
    ``(n, B, in)`` gives each member its own; the output is ``(n, B, out)``.
    Each member is initialised exactly like ``nn.Linear``'s default
    (``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` for weight and bias), so the
    ensemble is the same function family as ``n`` separate :class:`MLP`.

    With one output, ReLU or tanh, float32 or float64, and the C++ kernel
    available (:attr:`native`), three evaluations run on the kernel, which
    works through the batch in blocks of rows so that the activations stay
    in cache between the forward and the backward pass: :meth:`forward`
    without autograd (target critics), :meth:`mse_backward` and
    :meth:`min_output`. Each computes the same quantities on either path;
    the tests compare them.
    """

    def __init__(
        self,
        n_members: int,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int] = (256, 256),
        activation: Activation = "relu",
    ) -> None:
        super().__init__()
        if n_members < 1:
            raise ValueError(f"n_members must be >= 1, got {n_members}")
        if in_dim < 1 or out_dim < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"sizes must be >= 1, got {in_dim=}, {out_dim=}, {hidden=}")
        widths = [in_dim, *hidden, out_dim]
        self.n_members, self.in_dim, self.out_dim = n_members, in_dim, out_dim
        self.activation = activation
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in itertools.pairwise(widths):
            bound = 1.0 / math.sqrt(a)
            self.weights.append(nn.Parameter(torch.empty(n_members, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n_members, 1, b).uniform_(-bound, bound)))
        self.acts = nn.ModuleList(make_activation(activation, inplace=True) for _ in hidden)
        #: Whether the fused evaluations may use the C++ kernel (set False to force autograd).
        self.native = (
            out_dim == 1 and activation in ("relu", "tanh") and kernels.load("ensemble_mlp")
        )

    def _check_input(self, x: Tensor) -> Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.n_members, -1, -1)
        if x.dim() != 3 or x.shape[0] != self.n_members or x.shape[-1] != self.in_dim:
            raise ValueError(
                f"EnsembleMLP expects (B, {self.in_dim}) or ({self.n_members}, B, {self.in_dim}),"
                f" got {tuple(x.shape)}"
            )
        return x

    def _use_kernel(self, x: Tensor) -> bool:
        return self.native and x.dtype in (torch.float32, torch.float64) and x.device.type == "cpu"

    def _evaluate(self, x: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor]) -> Tensor:
        last = len(weights) - 1
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = self.acts[i](x)
        return x

    def forward(self, x: Tensor) -> Tensor:
        members_x = self._check_input(x)
        needs_grad = torch.is_grad_enabled() and (
            x.requires_grad or any(p.requires_grad for p in self.parameters())
        )
        if not needs_grad and self._use_kernel(x):
            return torch.ops.bpp.ensemble_mlp_forward(
                x, list(self.weights), list(self.biases), self.activation
            )
        return self._evaluate(members_x, list(self.weights), list(self.biases))

    def mse_backward(self, x: Tensor, target: Tensor, scale: float) -> tuple[Tensor, Tensor]:
        """``L = scale * sum_{i,b} (f_i(x_b) - y_b)^2`` and ``dL/dtheta`` into each ``.grad``.

        Like ``L.backward()`` on fresh gradients (each parameter's ``.grad`` is
        overwritten, not accumulated). ``x`` must not need a gradient; it is
        ``(B, in)`` or ``(n, B, in)``, ``target`` is ``(B,)``, the output
        width is 1. Returns ``(L, f(x))`` detached, shapes ``()`` and ``(n, B)``.
        """
        x = x.detach()
        members_x = self._check_input(x)
        if self.out_dim != 1 or target.shape != (x.shape[-2],):
            raise ValueError(
                f"mse_backward needs one output and a target of shape ({x.shape[-2]},), got "
                f"out_dim={self.out_dim} and target {tuple(target.shape)}"
            )
        target = target.detach()
        params = list(self.parameters())
        if self._use_kernel(x):
            for p in params:
                if p.grad is None:
                    p.grad = torch.empty_like(p)
            loss, out = torch.ops.bpp.ensemble_mlp_mse_grad_(
                x,
                target.to(x.dtype),
                list(self.weights),
                list(self.biases),
                [w.grad for w in self.weights],
                [b.grad for b in self.biases],
                self.activation,
                scale,
            )
            return loss, out
        with torch.enable_grad():
            out = self._evaluate(members_x, list(self.weights), list(self.biases)).squeeze(-1)
            loss = scale * (out - target).square().sum()
        set_grads(loss, params)
        return loss.detach(), out.detach()

    def min_output(self, features: Tensor, action: Tensor) -> Tensor:
        """``m_b = min_i f_i([features_b, action_b])``, shape ``(B,)``, with gradient in ``action``.

        ``features`` is ``(B, f)`` or ``(n, B, f)`` (one per member), ``action``
        is ``(B, k)`` with ``f + k = in_dim``, seen by every member. The
        parameters and ``features`` are constants here (SAC's actor loss:
        gradients flow to the action, not to the critics). Ties between
        members share the gradient evenly, as ``torch.amin``'s do.
        """
        if action.dim() != 2 or features.shape[-1] + action.shape[-1] != self.in_dim:
            raise ValueError(
                f"min_output needs features (..., f) and action (B, k) with f + k = {self.in_dim},"
                f" got {tuple(features.shape)} and {tuple(action.shape)}"
            )
        # Per-member features (n, B, f) see the action through an expand.
        action_in = action.expand(features.shape[0], -1, -1) if features.dim() == 3 else action
        x = torch.cat([features.detach(), action_in], dim=-1)
        members_x = self._check_input(x)
        weights = [w.detach() for w in self.weights]
        biases = [b.detach() for b in self.biases]
        if self._use_kernel(x):
            return _MinOutput.apply(x.detach(), action, weights, biases, self.activation)
        return self._evaluate(members_x, weights, biases).squeeze(-1).amin(0)


class _MinOutput(torch.autograd.Function):
    """:meth:`EnsembleMLP.min_output` on the kernel, which returns d m / d action with m."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx,
        x: Tensor,
        action: Tensor,
        weights: list[Tensor],
        biases: list[Tensor],
        activation: str,
    ) -> Tensor:
        m, grad = torch.ops.bpp.ensemble_mlp_min_input_grad(
            x, weights, biases, activation, action.shape[-1]
        )
        ctx.save_for_backward(grad)
        return m

    @staticmethod
    @once_differentiable
    def backward(  # type: ignore[override]
        ctx: torch.autograd.function.FunctionCtx, grad_m: Tensor
    ) -> tuple[Tensor | None, ...]:
        (grad,) = ctx.saved_tensors  # (B, k)
        return None, grad_m.unsqueeze(-1) * grad, None, None, None


class FlattenEncoder(nn.Module):
    """``(B, *obs_shape) -> (B, prod(obs_shape))``, no parameters."""

    def __init__(self, obs_shape: Sequence[int]) -> None:
        super().__init__()
        self.obs_shape = tuple(obs_shape)
        self.features_dim = math.prod(self.obs_shape)

    def forward(self, obs: Tensor) -> Tensor:
        return obs.reshape(obs.shape[0], self.features_dim)


class PointNetConfig(BaseModel):
    """Widths of :class:`PointNetEncoder`. ``full()`` is the paper's, ``small()`` is for CPU."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    point_dim: int = Field(
        6, ge=1, description="Numbers per point (Wahba: source xyz + target xyz)."
    )
    conv_widths: tuple[int, ...] = Field(
        (64, 128, 1024), min_length=1, description="Per-point 1x1 conv widths, before the max-pool."
    )
    head_widths: tuple[int, ...] = Field(
        (256, 128), description="Hidden widths of the head after the max-pool."
    )
    features_dim: int = Field(128, ge=1, description="Size of the output feature vector.")

    @classmethod
    def full(cls, features_dim: int = 128) -> PointNetConfig:
        """The paper's widths: convs 6->64->128->1024, head 1024->256->128->features."""
        return cls(features_dim=features_dim)

    @classmethod
    def small(cls, features_dim: int = 64) -> PointNetConfig:
        """A CPU preset, ~35x cheaper than ``full()``: convs 6->16->32->64, head 64->64->out."""
        return cls(conv_widths=(16, 32, 64), head_widths=(64,), features_dim=features_dim)


class PointNetEncoder(nn.Module):
    """PointNet-style encoder for point-cloud observations.

    Input ``(B, N, point_dim)`` or flat ``(B, N * point_dim)``; output
    ``(B, features_dim)``. Per point ``p_j``: ``h_j = g(p_j)`` with ``g`` the
    1x1 convolutions (a Linear applied to every point, which is the same
    map), then ``f = max_j h_j`` (order-invariant), then the head MLP. Every
    layer, including the last, is followed by PReLU, so the output is a
    feature vector for a following linear layer.

    Measured cost of one forward+backward (``net(x).sum().backward()``) at
    batch 256 with 100 points per cloud, ``torch.set_num_threads(1)``, on the
    development CPU (Intel Xeon, torch 2.13 CPU), mean of repeated calls:

    ====================  ==========  ================
    preset                parameters  forward+backward
    ====================  ==========  ================
    ``full()``            452,678     1.05 s
    ``small()``           11,093      0.030 s
    ====================  ==========  ================

    The per-point convolutions dominate, so the cost grows linearly with the
    number of points.
    """

    def __init__(self, config: PointNetConfig | None = None) -> None:
        super().__init__()
        cfg = config or PointNetConfig.full()
        self.config = cfg
        self.point_dim = cfg.point_dim
        self.features_dim = cfg.features_dim
        convs: list[nn.Module] = []
        widths = [cfg.point_dim, *cfg.conv_widths]
        for a, b in itertools.pairwise(widths):
            convs += [nn.Linear(a, b), nn.PReLU()]
        self.point_net = nn.Sequential(*convs)
        head: list[nn.Module] = []
        widths = [cfg.conv_widths[-1], *cfg.head_widths, cfg.features_dim]
        for a, b in itertools.pairwise(widths):
            head += [nn.Linear(a, b), nn.PReLU()]
        self.head = nn.Sequential(*head)

    def forward(self, obs: Tensor) -> Tensor:
        if obs.dim() == 2:
            if obs.shape[1] % self.point_dim:
                raise ValueError(
                    f"flat point cloud of width {obs.shape[1]} is not a multiple of"
                    f" point_dim={self.point_dim}"
                )
            obs = obs.reshape(obs.shape[0], -1, self.point_dim)
        if obs.dim() != 3 or obs.shape[-1] != self.point_dim:
            raise ValueError(
                f"PointNetEncoder expects (B, N, {self.point_dim}) or (B, N*{self.point_dim}),"
                f" got {tuple(obs.shape)}"
            )
        per_point = self.point_net(obs)  # (B, N, C)
        pooled = per_point.amax(dim=1)  # (B, C)
        return self.head(pooled)


class NetworkConfig(BaseModel):
    """Architecture of the actor and critic networks (SB3's ``policy_kwargs``).

    The network is ``encoder -> MLP(hidden) -> output``. SB3's state-based
    defaults are ``flatten`` with 256x256 ReLU (SAC) or 64x64 tanh (PPO). The
    paper's Wahba network is ``encoder='pointnet'`` with ``hidden=()``: the
    PointNet head ``1024 -> 256 -> 128 -> features`` and then one linear layer.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    encoder: Literal["flatten", "pointnet"] = Field(
        "flatten", description="'flatten' for state vectors, 'pointnet' for point clouds (Wahba)."
    )
    pointnet: PointNetConfig = Field(
        default_factory=PointNetConfig.full, description="PointNet widths (encoder='pointnet')."
    )
    hidden: tuple[int, ...] = Field(
        (256, 256), description="Hidden widths of the MLP after the encoder."
    )
    activation: Activation = Field("relu", description="Activation of the MLP after the encoder.")


def make_encoder(config: NetworkConfig, obs_shape: Sequence[int]) -> nn.Module:
    """The encoder named by ``config``; it has a ``features_dim`` attribute."""
    if config.encoder == "flatten":
        return FlattenEncoder(obs_shape)
    if config.encoder == "pointnet":
        return PointNetEncoder(config.pointnet)
    raise ValueError(f"unknown encoder {config.encoder!r}; allowed: 'flatten', 'pointnet'")
