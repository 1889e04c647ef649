"""Attention inside serialized patches that never span two scenes (:func:`build_patch_layout`,
:class:`SerializedAttention`), with an optional 3D rotary position embedding (:func:`apply_rope_3d`)."""

from __future__ import annotations

from typing import List, Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from .structure import Point, scene_counts


PatchGroup = Tuple[int, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def build_patch_layout(
    counts: torch.Tensor, patch_size: int, from_smallest_cloud: bool = False
) -> List[PatchGroup]:
    """Split each scene's serialized tokens into patches of K tokens (never across scenes).

    Scene b owns serial positions [s_b, s_b + n_b) (s_b = tokens of earlier scenes). K_b =
    min(patch_size, n_b), or min(patch_size, min_b n_b) with ``from_smallest_cloud`` (upstream rule
    without flash attention). Patch j of scene b covers [s_b + min(j K_b, n_b - K_b), + K_b): the last
    patch is the scene's last K_b tokens (equal to upstream's padding by repeated tokens); each token
    takes its output from the patch floor(local / K_b).

    Args:
        counts: (B,) long tokens per scene, all >= 1.
    Returns:
        One group per distinct K: (K, idx (P_K, K) serial positions of each patch, tok (T,) serial
        positions owned by these patches, row (T,) patch row in idx, slot (T,) position in that row).
    """
    if patch_size < 1:
        raise ValueError(f"patch_size must be >= 1, got {patch_size}")
    counts = counts.long()
    device = counts.device
    n_scene = counts.shape[0]
    if from_smallest_cloud:
        k_scene = torch.full_like(counts, min(patch_size, int(counts.min())))
    else:
        k_scene = counts.clamp(max=patch_size)
    start_scene = torch.cumsum(counts, 0) - counts
    n_patch_scene = (counts + k_scene - 1) // k_scene
    first_patch_scene = torch.cumsum(n_patch_scene, 0) - n_patch_scene
    scenes = torch.arange(n_scene, device=device)
    scene_of_patch = scenes.repeat_interleave(n_patch_scene)
    j = torch.arange(len(scene_of_patch), device=device) - first_patch_scene[scene_of_patch]
    k_patch = k_scene[scene_of_patch]
    patch_start = start_scene[scene_of_patch] + torch.minimum(j * k_patch, counts[scene_of_patch] - k_patch)
    n_tok = int(counts.sum())
    tok_all = torch.arange(n_tok, device=device)
    scene_of_tok = scenes.repeat_interleave(counts)
    local = tok_all - start_scene[scene_of_tok]
    patch_of_tok = first_patch_scene[scene_of_tok] + local // k_scene[scene_of_tok]
    slot_all = tok_all - patch_start[patch_of_tok]
    groups: List[PatchGroup] = []
    for k in torch.unique(k_scene).tolist():
        pmask = k_patch == k
        row_of_patch = torch.cumsum(pmask.long(), 0) - 1
        idx = patch_start[pmask][:, None] + torch.arange(k, device=device)[None, :]
        tok = torch.nonzero(pmask[patch_of_tok]).flatten()
        groups.append((int(k), idx, tok, row_of_patch[patch_of_tok[tok]], slot_all[tok]))
    return groups


def apply_rope_3d(x: torch.Tensor, pos: torch.Tensor, theta: float = 100.0, unit: float = 0.025) -> torch.Tensor:
    """3D rotary position embedding.

    The head dim d is split into three blocks of m = 2 * (d // 6) channels, one per axis (x, y, z);
    the remaining d - 3m channels pass unrotated. In the block of axis a, channel pair (i, i + m/2)
    is rotated by the angle (pos_a / unit) * theta ** (-i / (m/2)), i = 0..m/2-1.

    Args:
        x: (..., K, d) queries or keys.
        pos: (..., K, 3) positions in metres, broadcastable to x's leading dims.
        theta: frequency base; unit: metres per radian at the highest frequency.
    Returns:
        (..., K, d) rotated x. q·k of rotated vectors depends only on pos_q - pos_k.
    """
    d = x.shape[-1]
    m = 2 * (d // 6)
    if m == 0:
        raise ValueError(f"3D rotary embedding needs a head dim >= 6, got {d}")
    half = m // 2
    ang_dtype = torch.float64 if x.dtype == torch.float64 else torch.float32  # angles never below fp32
    inv_freq = theta ** (-torch.arange(half, device=x.device, dtype=ang_dtype) / half)
    ang = (pos.to(ang_dtype) / unit)[..., None] * inv_freq  # (..., K, 3, half)
    cos, sin = ang.cos().to(x.dtype), ang.sin().to(x.dtype)
    xr = x[..., : 3 * m].unflatten(-1, (3, 2, half))  # (..., K, 3, 2, half)
    x1, x2 = xr[..., 0, :], xr[..., 1, :]
    rot = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-2).flatten(-3)
    return torch.cat([rot, x[..., 3 * m :]], dim=-1)


class SerializedAttention(nn.Module):
    """Multi-head softmax attention inside serialized patches of each scene.

    ``forward(point, feat) -> (n, C)``: ``feat`` (n, C) is the (normed) input; uses
    ``point.serialized_order/inverse[order_index]`` and ``point.batch`` (and ``point.coord`` for the
    rotary variant). Patch layout per :func:`build_patch_layout`, cached on the point.
    """

    def __init__(
        self,
        channels: int,
        num_heads: int,
        patch_size: int,
        qkv_bias: bool = True,
        qk_scale: Optional[float] = None,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        order_index: int = 0,
        patch_size_from_smallest_cloud: bool = False,
        rope: bool = False,
        rope_theta: float = 100.0,
        rope_unit: float = 0.025,
    ) -> None:
        super().__init__()
        if channels % num_heads != 0:
            raise ValueError(f"channels {channels} must be divisible by num_heads {num_heads}")
        self.channels, self.num_heads, self.head_dim = channels, num_heads, channels // num_heads
        if rope and self.head_dim < 6:
            raise ValueError(f"rotary attention needs head dim >= 6, got {channels}/{num_heads}={self.head_dim}")
        self.patch_size = int(patch_size)
        self.scale = qk_scale
        self.attn_drop = float(attn_drop)
        self.order_index = int(order_index)
        self.patch_size_from_smallest_cloud = bool(patch_size_from_smallest_cloud)
        self.rope, self.rope_theta, self.rope_unit = bool(rope), float(rope_theta), float(rope_unit)
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.proj_drop = nn.Dropout(proj_drop)

    def layout(self, point: Point) -> List[PatchGroup]:
        key = f"patch_layout_{self.patch_size}_{int(self.patch_size_from_smallest_cloud)}"
        if key not in point:
            point[key] = build_patch_layout(
                scene_counts(point["batch"]), self.patch_size, self.patch_size_from_smallest_cloud
            )
        return point[key]

    def forward(self, point: Point, feat: torch.Tensor) -> torch.Tensor:
        if "serialized_order" not in point:
            raise ValueError("SerializedAttention needs a serialized Point (call serialize(point, ...) first)")
        n, c = feat.shape
        h, d = self.num_heads, self.head_dim
        oi = self.order_index % point["serialized_order"].shape[0]
        order = point["serialized_order"][oi]
        inverse = point["serialized_inverse"][oi]
        qkv_s = self.qkv(feat)[order]  # (n, 3C) in serial order
        pos_s = point["coord"][order] if self.rope else None
        dropout = self.attn_drop if self.training else 0.0
        out_s = feat.new_zeros(n, c)
        for k, idx, tok, row, slot in self.layout(point):
            q, kk, v = qkv_s[idx].view(idx.shape[0], k, 3, h, d).permute(2, 0, 3, 1, 4).unbind(0)
            if pos_s is not None:
                pos = pos_s[idx]
                pos = (pos - pos[:, :1])[:, None]  # per-patch relative (exactly translation invariant)
                q = apply_rope_3d(q, pos, self.rope_theta, self.rope_unit)
                kk = apply_rope_3d(kk, pos, self.rope_theta, self.rope_unit)
            o = F.scaled_dot_product_attention(q, kk, v, dropout_p=dropout, scale=self.scale)
            o = o.transpose(1, 2).reshape(idx.shape[0], k, c)
            out_s = out_s.index_put((tok,), o[row, slot])
        return self.proj_drop(self.proj(out_s[inverse]))
