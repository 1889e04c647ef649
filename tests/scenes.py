"""Small seeded scenes in SpatialLM's row format, for tests (importable: pytest puts tests/ on sys.path)."""

from __future__ import annotations

import torch

GRID_SIZE = 32.0 / 1280  # SpatialLM's default grid: 32 m / num_bins


def make_scene(n: int = 1500, seed: int = 0, groups=None, extent: float = 3.0) -> dict:
    """A random scene: host rows ``[grid(3), xyz(3), rgb(3)]`` (unique voxels) and per-point group ids.

    Returns dict with ``rows`` (n, 9) float32 and ``groups`` (n,) long (all four groups present by default).
    """
    g = torch.Generator().manual_seed(seed)
    cells = int(extent / GRID_SIZE)
    flat = torch.randperm(cells**3, generator=g)[:n]
    grid = torch.stack([flat // (cells * cells), (flat // cells) % cells, flat % cells], dim=1).float()
    xyz = grid * GRID_SIZE + torch.rand(n, 3, generator=g) * GRID_SIZE * 0.5
    rgb = torch.rand(n, 3, generator=g) * 2 - 1
    if groups is None:
        groups = torch.randint(0, 4, (n,), generator=g)
    return {"rows": torch.cat([grid, xyz, rgb], dim=1), "groups": groups}
