"""Networks shared by SAC and PPO.

Every network is an *encoder* (observation -> feature vector, shape
``(B, features_dim)``) followed by an MLP. Two encoders exist:

- :class:`FlattenEncoder` for state observations (no parameters, like
  Stable-Baselines3's ``FlattenExtractor``);
- :class:`PointNetEncoder`, the paper's encoder for Wahba: per-point 1x1
  convolutions ``6 -> 64 -> 128 -> 1024``, a max-pool over points, then a head
  ``1024 -> 256 -> 128 -> features``, all with PReLU.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor, nn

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
        """A CPU preset: convs 6->16->32->64, head 64->64->out (costs: benchmarks/README.md)."""
        return cls(conv_widths=(16, 32, 64), head_widths=(64,), features_dim=features_dim)


class PointNetEncoder(nn.Module):
    """PointNet-style encoder for point-cloud observations.

    Input ``(B, N, point_dim)`` or flat ``(B, N * point_dim)``; output
    ``(B, features_dim)``. Per point ``p_j``: ``h_j = g(p_j)`` with ``g`` the
    1x1 convolutions (a Linear applied to every point, which is the same
    map), then ``f = max_j h_j`` (order-invariant), then the head MLP. Every
    layer, including the last, is followed by PReLU, so the output is a
    feature vector for a following linear layer. The per-point convolutions
    dominate the cost, which grows linearly with the number of points.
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


def make_encoder(
    config: NetworkConfig, obs_shape: Sequence[int]
) -> FlattenEncoder | PointNetEncoder:
    """The encoder named by ``config``; it has a ``features_dim`` attribute."""
    if config.encoder == "flatten":
        return FlattenEncoder(obs_shape)
    if config.encoder == "pointnet":
        return PointNetEncoder(config.pointnet)
    raise ValueError(f"unknown encoder {config.encoder!r}; allowed: 'flatten', 'pointnet'")
