"""Sonata-like point encoder: pure-torch look-alike of the Sonata backbone SpatialLM1.1 uses.

Structural contract (what hosts and hooks rely on):
- ``embedding.stem.linear`` (``nn.Linear(in_channels, enc_channels[0])``), ``embedding.stem.norm``
  (LayerNorm), ``embedding.stem.act`` (GELU); the Linear is called once per forward as a module.
- ``enc.enc0 .. enc.enc{S-1}``: stages (``down`` pooling for s > 0, ``block{i}``), each returning a
  :class:`~spatiallm_rgbb.models.point.Point`.
- ``forward(data_dict) -> Tensor (n_tokens, enc_channels[-1])``; tokens grouped by scene (scene 0
  first). With ``enable_fourier_encode`` the pooled grid coords are Fourier encoded (63 channels)
  and ``input_proj`` maps C + 63 -> C.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import torch
import torch.nn as nn

from .point import SerializedEncoder, fourier_encode

FOURIER_BANDS = 10
FOURIER_SAMPLE_RATE = 60.0


class SonataLike(SerializedEncoder):
    """Sonata-like encoder (encoder only).

    Args (upstream Sonata keywords; tiny defaults):
        in_channels: width of ``feat`` (xyz + rgb = 6).
        order: serialization orders, cycled over the blocks of a stage ("z", "z-trans").
        stride: pooling stride between consecutive stages (len = stages - 1).
        enc_depths, enc_channels, enc_num_head, enc_patch_size: per-stage blocks, width, heads, patch.
        mlp_ratio, qkv_bias, qk_scale, attn_drop, proj_drop: block details.
        drop_path: max stochastic-depth rate (linear over blocks; only active in train mode).
        shuffle_orders: permute the order list with ``torch.randperm`` at each serialization.
        enable_fourier_encode, num_bins: Fourier encoding of pooled grid coords normalised by
            ``reduced_grid_size - 1``, ``reduced_grid_size = int(num_bins / 2 ** len(stride))``.
        patch_size_from_smallest_cloud: False -> patch size per scene = min(enc_patch_size, its
            tokens) (batching invariant); True -> upstream non-flash rule min(enc_patch_size,
            tokens of the smallest scene in the call).
        enc_mode: must be True (no decoder). mask_token: accepted for upstream compatibility and
            ignored (upstream's mask token is disabled too).

    Input ``data_dict``: ``coord`` (n, 3) float metres, ``grid_coord`` (n, 3) int >= 0, ``feat``
    (n, in_channels) float, ``batch`` (n,) long sorted (or ``offset``; absent = one scene).
    """

    def __init__(
        self,
        in_channels: int = 6,
        order: Sequence[str] = ("z", "z-trans"),
        stride: Sequence[int] = (2, 2),
        enc_depths: Sequence[int] = (1, 1, 1),
        enc_channels: Sequence[int] = (16, 32, 64),
        enc_num_head: Sequence[int] = (1, 2, 4),
        enc_patch_size: Sequence[int] = (64, 64, 64),
        mlp_ratio: float = 2,
        qkv_bias: bool = True,
        qk_scale: Optional[float] = None,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        drop_path: float = 0.0,
        shuffle_orders: bool = False,
        enable_fourier_encode: bool = True,
        num_bins: int = 1280,
        patch_size_from_smallest_cloud: bool = False,
        enc_mode: bool = True,
        mask_token: bool = False,
    ) -> None:
        if not enc_mode:
            raise ValueError("SonataLike implements the encoder only: enc_mode must be True, got False")
        super().__init__(
            in_channels=in_channels,
            order=order,
            stride=stride,
            enc_depths=enc_depths,
            enc_channels=enc_channels,
            enc_num_head=enc_num_head,
            enc_patch_size=enc_patch_size,
            mlp_ratio=mlp_ratio,
            qkv_bias=qkv_bias,
            qk_scale=qk_scale,
            attn_drop=attn_drop,
            proj_drop=proj_drop,
            drop_path=drop_path,
            shuffle_orders=shuffle_orders,
            patch_size_from_smallest_cloud=patch_size_from_smallest_cloud,
            rope=False,
        )
        self.enc_mode = True
        self.num_bins = int(num_bins)
        self.enable_fourier_encode = bool(enable_fourier_encode)
        self.reduced_grid_size = int(num_bins / 2 ** len(self.stride))
        c = self.enc_channels[-1]
        if self.enable_fourier_encode:
            if self.reduced_grid_size < 2:
                raise ValueError(
                    f"num_bins {num_bins} / 2**{len(self.stride)} = {self.reduced_grid_size} < 2: "
                    "Fourier normalisation by (reduced_grid_size - 1) needs num_bins >= 2**(len(stride)+1)"
                )
            self.input_proj: Optional[nn.Linear] = nn.Linear(c + 3 * (2 * FOURIER_BANDS + 1), c)
        else:
            self.input_proj = None

    def forward(self, data_dict: dict) -> torch.Tensor:
        """Encode; returns (n_tokens, enc_channels[-1]) float, rows grouped by scene."""
        point = self.encode(data_dict)
        context = point["feat"]
        if self.input_proj is not None:
            norm_coords = point["grid_coord"].to(context.dtype) / (self.reduced_grid_size - 1)
            enc = fourier_encode(norm_coords, FOURIER_BANDS, FOURIER_SAMPLE_RATE)
            context = self.input_proj(torch.cat([context, enc], dim=-1))
        return context


def sonata_like_tiny(**overrides: Any) -> SonataLike:
    """Tiny CPU config (3 stages, widths 16/32/64, patch 64); overrides go to :class:`SonataLike`."""
    return SonataLike(**overrides)


def sonata_like_spatiallm11(**overrides: Any) -> SonataLike:
    """SpatialLM1.1's Sonata config: widths (48, 96, 192, 384, 512), heads (3, 6, 12, 24, 32), depths
    (3, 3, 3, 12, 3), stride 2 x4, patch 1024, mlp_ratio 4, num_bins 1280, Fourier encode on.

    Like SpatialLM's construction it keeps upstream Sonata's defaults ``drop_path=0.3`` and
    ``shuffle_orders=True`` (stochastic in train mode; RNG-consuming, order-shuffling even in eval);
    pass ``drop_path=0.0, shuffle_orders=False`` for a deterministic model.
    """
    cfg = dict(
        in_channels=6,
        order=("z", "z-trans"),
        stride=(2, 2, 2, 2),
        enc_depths=(3, 3, 3, 12, 3),
        enc_channels=(48, 96, 192, 384, 512),
        enc_num_head=(3, 6, 12, 24, 32),
        enc_patch_size=(1024, 1024, 1024, 1024, 1024),
        mlp_ratio=4,
        num_bins=1280,
        enable_fourier_encode=True,
        drop_path=0.3,
        shuffle_orders=True,
    )
    cfg.update(overrides)
    return SonataLike(**cfg)
