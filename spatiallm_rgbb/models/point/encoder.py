"""The encoder assembly shared by ``sonata_like`` and ``utonia_like``: the input :class:`Embedding`, the staged
:class:`SerializedEncoder` (pooling + blocks per stage) and :func:`fourier_encode`."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Optional, Sequence

import torch
import torch.nn as nn

from .blocks import Block
from .pooling import GridPooling
from .serialization import SUPPORTED_ORDERS, serialize
from .structure import Point, check_encoder_input


class Embedding(nn.Module):
    """Input stem: ``stem.linear`` (Linear in_channels -> C) -> ``stem.norm`` (LayerNorm) ->
    ``stem.act`` (GELU); ``forward(point) -> point`` with ``feat`` (n, C)."""

    def __init__(self, in_channels: int, embed_channels: int) -> None:
        super().__init__()
        self.in_channels, self.embed_channels = in_channels, embed_channels
        self.stem = nn.Sequential(
            OrderedDict(
                linear=nn.Linear(in_channels, embed_channels),
                norm=nn.LayerNorm(embed_channels),
                act=nn.GELU(),
            )
        )

    def forward(self, point: Point) -> Point:
        point["feat"] = self.stem(point["feat"])
        return point


def _as_tuple(value: Any, n: int, name: str) -> tuple:
    t = tuple(value) if isinstance(value, (list, tuple)) else (value,) * n
    if len(t) != n:
        raise ValueError(f"{name} needs {n} entries (one per stage), got {len(t)}: {t}")
    return t


class SerializedEncoder(nn.Module):
    """Shared encoder body: stem -> serialization -> stages ``enc.enc0 .. enc.enc{S-1}``.

    Stage s > 0 starts with ``down`` (:class:`GridPooling`, stride[s-1]) and every stage holds
    ``block0 .. block{depth-1}`` (:class:`Block`, order_index = i % len(order)). Drop-path rates rise
    linearly from 0 to ``drop_path`` over all blocks. :meth:`encode` returns the last stage's Point.
    """

    def __init__(
        self,
        *,
        in_channels: int,
        order: Sequence[str],
        stride: Sequence[int],
        enc_depths: Sequence[int],
        enc_channels: Sequence[int],
        enc_num_head: Sequence[int],
        enc_patch_size: Sequence[int],
        mlp_ratio: float,
        qkv_bias: bool,
        qk_scale: Optional[float],
        attn_drop: float,
        proj_drop: float,
        drop_path: float,
        shuffle_orders: bool,
        patch_size_from_smallest_cloud: bool,
        rope: bool = False,
        rope_theta: float = 100.0,
        rope_unit: float = 0.025,
    ) -> None:
        super().__init__()
        self.order = (order,) if isinstance(order, str) else tuple(order)
        for o in self.order:
            if o not in SUPPORTED_ORDERS:
                raise ValueError(f"order entries must be in {SUPPORTED_ORDERS}, got {o!r}")
        n_stage = len(enc_depths)
        if n_stage < 1:
            raise ValueError("enc_depths needs at least one stage")
        stride = tuple(stride)
        if len(stride) != n_stage - 1:
            raise ValueError(f"stride needs {n_stage - 1} entries for {n_stage} stages, got {len(stride)}")
        enc_channels = _as_tuple(enc_channels, n_stage, "enc_channels")
        enc_num_head = _as_tuple(enc_num_head, n_stage, "enc_num_head")
        enc_patch_size = _as_tuple(enc_patch_size, n_stage, "enc_patch_size")
        self.in_channels = in_channels
        self.stride = stride
        self.enc_channels = enc_channels
        self.num_stages = n_stage
        self.shuffle_orders = bool(shuffle_orders)
        self.patch_size_from_smallest_cloud = bool(patch_size_from_smallest_cloud)
        self.embedding = Embedding(in_channels, enc_channels[0])
        rates = torch.linspace(0, drop_path, sum(enc_depths)).tolist() if sum(enc_depths) else []
        stages = OrderedDict()
        for s in range(n_stage):
            mods = OrderedDict()
            if s > 0:
                mods["down"] = GridPooling(enc_channels[s - 1], enc_channels[s], stride[s - 1])
            for i in range(enc_depths[s]):
                mods[f"block{i}"] = Block(
                    enc_channels[s],
                    enc_num_head[s],
                    enc_patch_size[s],
                    mlp_ratio=mlp_ratio,
                    qkv_bias=qkv_bias,
                    qk_scale=qk_scale,
                    attn_drop=attn_drop,
                    proj_drop=proj_drop,
                    drop_path=rates[sum(enc_depths[:s]) + i],
                    order_index=i % len(self.order),
                    patch_size_from_smallest_cloud=patch_size_from_smallest_cloud,
                    rope=rope,
                    rope_theta=rope_theta,
                    rope_unit=rope_unit,
                )
            stages[f"enc{s}"] = nn.Sequential(mods)
        self.enc = nn.Sequential(stages)

    def encode(self, data_dict: dict) -> Point:
        """Run stem, serialization and all stages; return the last stage's Point (see class doc)."""
        point = Point(data_dict)
        check_encoder_input(point, type(self).__name__)
        point = self.embedding(point)
        serialize(point, self.order, shuffle_orders=self.shuffle_orders)
        for key in [k for k in point if k.startswith("subm_neighbors") or k.startswith("patch_layout")]:
            del point[key]  # stale caches from a caller-supplied Point
        return self.enc(point)


def fourier_encode(vec: torch.Tensor, num_bands: int = 10, sample_rate: float = 60.0) -> torch.Tensor:
    """Fourier features of (n, D) values (typically in [0, 1]).

    Frequencies f_j = pi * linspace(1, sample_rate / 2, num_bands). Returns (n, (2 num_bands + 1) D)
    laid out as [vec, sin(f_0 vec), cos(f_0 vec), sin(f_1 vec), ...], each a block of D columns.
    """
    n, d = vec.shape
    freqs = torch.linspace(1.0, sample_rate / 2.0, num_bands, device=vec.device, dtype=vec.dtype) * torch.pi
    ang = freqs[None, :, None] * vec[:, None, :]  # (n, bands, D)
    enc = torch.stack([ang.sin(), ang.cos()], dim=2).reshape(n, 2 * num_bands, d)
    return torch.cat([vec[:, None, :], enc], dim=1).flatten(1)
