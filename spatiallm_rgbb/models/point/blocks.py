"""The transformer block of the encoders: :class:`DropPath`, :class:`MLP`, :class:`ConvPositionEncoding` (the
sparse-conv CPE) and :class:`Block` (CPE, serialized attention, MLP, each residual)."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn

from .attention import SerializedAttention
from .sparse_conv import SubMConv3d
from .structure import Point


class DropPath(nn.Module):
    """Stochastic depth per row: in training, zero a whole row (token) of the residual with
    probability p and scale the kept rows by 1 / (1 - p). Identity in eval or with p = 0."""

    def __init__(self, drop_prob: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= drop_prob < 1.0:
            raise ValueError(f"drop_prob must be in [0, 1), got {drop_prob}")
        self.drop_prob = float(drop_prob)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.drop_prob == 0.0 or not self.training:
            return x
        keep = 1.0 - self.drop_prob
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"drop_prob={self.drop_prob}"


class MLP(nn.Module):
    """fc1 -> GELU -> dropout -> fc2 -> dropout, (n, C) -> (n, C)."""

    def __init__(self, channels: int, hidden: int, drop: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(channels, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, channels)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class ConvPositionEncoding(nn.Module):
    """Conditional positional encoding: submanifold conv (k=3) -> Linear -> LayerNorm; (n, C)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = SubMConv3d(channels, channels, kernel_size=3, bias=True)
        self.linear = nn.Linear(channels, channels)
        self.norm = nn.LayerNorm(channels)

    def forward(self, point: Point) -> torch.Tensor:
        return self.norm(self.linear(self.conv(point)))


class Block(nn.Module):
    """Pre-norm transformer block on a serialized Point; ``forward(point) -> point`` (feat updated).

    feat += cpe(point); feat += drop_path(attn(norm1(feat))); feat += drop_path(mlp(norm2(feat))).
    ``rope=True`` gives the Utonia-like rotary attention.
    """

    def __init__(
        self,
        channels: int,
        num_heads: int,
        patch_size: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        qk_scale: Optional[float] = None,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        drop_path: float = 0.0,
        order_index: int = 0,
        patch_size_from_smallest_cloud: bool = False,
        rope: bool = False,
        rope_theta: float = 100.0,
        rope_unit: float = 0.025,
    ) -> None:
        super().__init__()
        self.cpe = ConvPositionEncoding(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(
            channels,
            num_heads,
            patch_size,
            qkv_bias=qkv_bias,
            qk_scale=qk_scale,
            attn_drop=attn_drop,
            proj_drop=proj_drop,
            order_index=order_index,
            patch_size_from_smallest_cloud=patch_size_from_smallest_cloud,
            rope=rope,
            rope_theta=rope_theta,
            rope_unit=rope_unit,
        )
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = MLP(channels, int(channels * mlp_ratio), drop=proj_drop)
        self.drop_path = DropPath(drop_path) if drop_path > 0.0 else nn.Identity()

    def forward(self, point: Point) -> Point:
        point["feat"] = point["feat"] + self.cpe(point)
        point["feat"] = point["feat"] + self.drop_path(self.attn(point, self.norm1(point["feat"])))
        point["feat"] = point["feat"] + self.drop_path(self.mlp(self.norm2(point["feat"])))
        return point
