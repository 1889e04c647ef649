"""Submanifold sparse 3D convolution in pure torch: (batch, grid) keys hashed with sort/searchsorted to find each
voxel's occupied neighbours, a gather-and-matmul convolution over them, and the :class:`SubMConv3d` module."""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn as nn

from .structure import Point


def pack_keys(batch: torch.Tensor, grid: torch.Tensor, size: int) -> torch.Tensor:
    """Pack (batch, x, y, z) with 0 <= x, y, z < size into one int64 key (mixed radix)."""
    b = batch.long()
    g = grid.long()
    return ((b * size + g[:, 0]) * size + g[:, 1]) * size + g[:, 2]


def check_key_range(n_batch: int, size: int) -> None:
    if n_batch * size**3 >= 2**62:
        raise ValueError(f"voxel keys overflow int64: {n_batch} scenes x grid extent {size}^3")


def kernel_offsets(kernel_size: int = 3, device: Optional[torch.device] = None) -> torch.Tensor:
    """(kernel_size**3, 3) long neighbour offsets, x slowest, z fastest (offset index k =
    ((dx+r)*ks + (dy+r))*ks + (dz+r), r = kernel_size // 2)."""
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd int, got {kernel_size}")
    r = kernel_size // 2
    a = torch.arange(-r, r + 1, device=device)
    return torch.stack(torch.meshgrid(a, a, a, indexing="ij"), dim=-1).reshape(-1, 3)


def submanifold_neighbors(
    grid_coord: torch.Tensor, batch: torch.Tensor, kernel_size: int = 3
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Voxel table and kernel neighbours of the occupied voxels.

    Points with the same (batch, grid_coord) share one voxel.

    Args:
        grid_coord: (n, 3) integer >= 0.
        batch: (n,) integer scene index.
        kernel_size: odd kernel edge.
    Returns:
        voxel_of_point: (n,) long voxel index of each point (voxels sorted by (batch, x, y, z)).
        neighbors: (V, kernel_size**3) long; entry [v, k] is the voxel at offset k of
        :func:`kernel_offsets` from voxel v in the same scene, or -1 where that voxel is empty.
    """
    r = kernel_size // 2
    size = int(grid_coord.max()) + 1 + 2 * r
    n_batch = int(batch.max()) + 1
    check_key_range(n_batch, size)
    keys = pack_keys(batch, grid_coord.long() + r, size)
    uniq, voxel_of_point = torch.unique(keys, sorted=True, return_inverse=True)
    off = kernel_offsets(kernel_size, device=grid_coord.device)
    delta = (off[:, 0] * size + off[:, 1]) * size + off[:, 2]  # (K3,)
    query = uniq[:, None] + delta[None, :]  # (V, K3); no carries: coords + r + d stay in [0, size)
    pos = torch.searchsorted(uniq, query).clamp_(max=len(uniq) - 1)
    found = uniq[pos] == query
    neighbors = torch.where(found, pos, torch.full_like(pos, -1))
    return voxel_of_point, neighbors


def neighbor_pairs(neighbors: torch.Tensor) -> List[Tuple[torch.Tensor, torch.Tensor]]:
    """Per kernel offset k, the (dst voxel, src voxel) pairs with src = neighbors[dst, k] >= 0.

    Args:
        neighbors: (V, K3) from :func:`submanifold_neighbors`.
    Returns:
        K3 pairs of (P_k,) long tensors (dst ascending).
    """
    valid = neighbors.t() >= 0  # (K3, V)
    k_idx, dst = torch.nonzero(valid, as_tuple=True)  # sorted by k, then dst
    src = neighbors.t()[k_idx, dst]
    sizes = valid.sum(1).tolist()
    return list(zip(torch.split(dst, sizes), torch.split(src, sizes)))


def submanifold_conv3d(
    feat: torch.Tensor,
    voxel_of_point: torch.Tensor,
    pairs: Sequence[Tuple[torch.Tensor, torch.Tensor]],
    weight: torch.Tensor,
    bias: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Submanifold sparse 3D convolution (outputs only at occupied voxels).

    out[i] = bias + sum_k sum_{j in voxel(v_i + offset_k)} feat[j] @ weight[k]; points sharing a voxel
    are summed as that voxel's input and all receive the voxel's output. Work is proportional to the
    number of occupied neighbour pairs (a loop over the K3 kernel offsets, none over points).

    Args:
        feat: (n, Cin).
        voxel_of_point: (n,) from :func:`submanifold_neighbors`.
        pairs: K3 (dst, src) voxel pairs from :func:`neighbor_pairs`.
        weight: (K3, Cin, Cout), offset order of :func:`kernel_offsets`.
        bias: (Cout,) or None.
    Returns:
        (n, Cout).
    """
    if len(pairs) != weight.shape[0]:
        raise ValueError(f"got {len(pairs)} offset pair lists for a kernel of {weight.shape[0]} offsets")
    n_vox = int(voxel_of_point.max()) + 1 if voxel_of_point.numel() else 0
    cin, cout = weight.shape[1], weight.shape[2]
    if n_vox == feat.shape[0]:
        # one point per voxel: voxel v holds exactly one point -> permute instead of summing
        vox_feat = feat.new_empty(feat.shape).index_copy(0, voxel_of_point, feat)
    else:
        vox_feat = feat.new_zeros(n_vox, cin).index_add(0, voxel_of_point, feat)
    out = vox_feat.new_zeros(n_vox, cout)
    for k, (dst, src) in enumerate(pairs):
        if dst.numel():
            out.index_add_(0, dst, vox_feat[src] @ weight[k])
    if bias is not None:
        out = out + bias
    return out[voxel_of_point]


class SubMConv3d(nn.Module):
    """Submanifold sparse conv over a Point (``feat``, ``grid_coord``, ``batch``).

    ``forward(point) -> (n, out_channels)``. ``(voxel_of_point, neighbor pairs)`` are cached on the
    Point under ``"subm_neighbors_k{kernel_size}"`` (shared by all blocks of one stage).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True) -> None:
        super().__init__()
        kernel_offsets(kernel_size)  # validates
        self.in_channels, self.out_channels, self.kernel_size = in_channels, out_channels, kernel_size
        k3 = kernel_size**3
        self.weight = nn.Parameter(torch.empty(k3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        bound = 1.0 / (k3 * in_channels) ** 0.5
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, point: Point) -> torch.Tensor:
        key = f"subm_neighbors_k{self.kernel_size}"
        if key not in point:
            voxel_of_point, neighbors = submanifold_neighbors(point["grid_coord"], point["batch"], self.kernel_size)
            point[key] = (voxel_of_point, neighbor_pairs(neighbors))
        voxel_of_point, pairs = point[key]
        return submanifold_conv3d(point["feat"], voxel_of_point, pairs, self.weight, self.bias)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"
