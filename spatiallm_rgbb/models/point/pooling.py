"""Stride-2 voxel max pooling between encoder stages (:class:`GridPooling`)."""

from __future__ import annotations

import torch
import torch.nn as nn

from .serialization import SUPPORTED_ORDERS, serialize
from .sparse_conv import check_key_range, pack_keys
from .structure import Point


class GridPooling(nn.Module):
    """Stride-s voxel pooling: cluster points by (batch, grid_coord // s).

    ``forward(point) -> Point`` with V clusters sorted by (batch, x, y, z): ``feat`` =
    act(norm(amax over the cluster of proj(feat))) (V, out_channels), ``coord`` = cluster mean (metres),
    ``grid_coord`` = cluster coords (V, 3) long, ``batch`` kept, ``offset`` rebuilt, ``pooling_inverse``
    (n,) cluster of each parent point, ``pooling_parent`` the parent Point; re-serialized with the
    parent's order names and shuffle flag. ``grid_size`` (if present) is multiplied by s.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 2) -> None:
        super().__init__()
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.stride = int(stride)
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = nn.LayerNorm(out_channels)
        self.act = nn.GELU()

    def forward(self, point: Point) -> Point:
        grid = torch.div(point["grid_coord"].long(), self.stride, rounding_mode="floor")
        batch = point["batch"].long()
        size = int(grid.max()) + 1
        check_key_range(int(batch.max()) + 1, size)
        keys = pack_keys(batch, grid, size)
        _, cluster, counts = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
        n_clu = counts.shape[0]
        n = keys.shape[0]
        head = torch.full((n_clu,), n, dtype=torch.long, device=keys.device).scatter_reduce(
            0, cluster, torch.arange(n, device=keys.device), reduce="amin", include_self=True
        )
        feat = self.proj(point["feat"])
        c = feat.shape[1]
        pooled = feat.new_zeros(n_clu, c).scatter_reduce(
            0, cluster[:, None].expand(-1, c), feat, reduce="amax", include_self=False
        )
        coord = point["coord"]
        coord_mean = coord.new_zeros(n_clu, 3).index_add(0, cluster, coord) / counts[:, None].to(coord.dtype)
        new = Point(
            feat=pooled,
            coord=coord_mean,
            grid_coord=grid[head],
            batch=batch[head],
            pooling_inverse=cluster,
            pooling_parent=point,
        )
        if "grid_size" in point:
            new["grid_size"] = point["grid_size"] * self.stride
        new["feat"] = self.act(self.norm(new["feat"]))
        return serialize(new, point.get("order", SUPPORTED_ORDERS), point.get("shuffle_orders", False))
