"""Utonia-like point encoder: pure-torch look-alike of Utonia's PointTransformerV3 (encoder mode).

Same stem path (``embedding.stem.linear`` / ``.norm`` / ``.act``) and input dict as
:mod:`~spatiallm_rgbb.models.sonata_like`; attention uses a 3D rotary position embedding of the
tokens' metric ``coord`` (head dim split in three parts, one per axis; see
:func:`~spatiallm_rgbb.models.point.apply_rope_3d`). ``forward`` returns the last stage's
:class:`~spatiallm_rgbb.models.point.Point` itself: token features in ``point.feat`` (also
``point.sparse_conv_feat.features``), with ``batch``, ``offset``, ``grid_coord`` and ``coord`` (metres)
of the pooled tokens. No Fourier encoding.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

from .point import Point, SerializedEncoder, SparseFeatView


class UtoniaLike(SerializedEncoder):
    """Utonia-like encoder (encoder only, ``enc_mode=True``).

    Args: as :class:`~spatiallm_rgbb.models.sonata_like.SonataLike` (no Fourier options), plus
        rope_theta: rotary frequency base; rope_unit: metres per radian at the highest frequency.
    Every stage's head dim (enc_channels / enc_num_head) must be >= 6.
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
        patch_size_from_smallest_cloud: bool = False,
        rope_theta: float = 100.0,
        rope_unit: float = 0.025,
        enc_mode: bool = True,
    ) -> None:
        if not enc_mode:
            raise ValueError("UtoniaLike implements the encoder only: enc_mode must be True, got False")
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
            rope=True,
            rope_theta=rope_theta,
            rope_unit=rope_unit,
        )
        self.enc_mode = True

    def forward(self, data_dict: dict) -> Point:
        """Encode; returns the pooled-token Point (``feat`` (n_tokens, enc_channels[-1]), ``batch``,
        ``offset``, ``grid_coord``, ``coord``, ``sparse_conv_feat``), tokens grouped by scene."""
        point = self.encode(data_dict)
        point["sparse_conv_feat"] = SparseFeatView(point["feat"], point["batch"], point["grid_coord"])
        return point


def utonia_like_tiny(**overrides: Any) -> UtoniaLike:
    """Tiny CPU config (3 stages, widths 16/32/64, heads 1/2/4, patch 64)."""
    return UtoniaLike(**overrides)


def utonia_like_base(**overrides: Any) -> UtoniaLike:
    """Base widths like SpatialLM1.1's Sonata: channels (48, 96, 192, 384, 512), heads (3, 6, 12, 24,
    32) (head dim 16), depths (3, 3, 3, 12, 3), stride 2 x4, patch 1024, mlp_ratio 4."""
    cfg = dict(
        in_channels=6,
        order=("z", "z-trans"),
        stride=(2, 2, 2, 2),
        enc_depths=(3, 3, 3, 12, 3),
        enc_channels=(48, 96, 192, 384, 512),
        enc_num_head=(3, 6, 12, 24, 32),
        enc_patch_size=(1024, 1024, 1024, 1024, 1024),
        mlp_ratio=4,
    )
    cfg.update(overrides)
    return UtoniaLike(**cfg)
