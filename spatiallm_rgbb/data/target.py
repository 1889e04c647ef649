"""Click / target-only inputs: only the target's support points get an active colour, all else black.

A target is given as

* a set of scene point indices (:func:`target_groups_from_indices`);
* an instance mask in a reference view whose pixels are scene points, i.e. a view of a
  :func:`~spatiallm_rgbb.data.lift.lift_views` result (:func:`target_groups_from_pixel_index`);
* an instance mask in a reference view with its aligned point map, for a scene cloud that came
  from elsewhere: a scene point is a target support point when its voxel (edge ``voxel_size``,
  anchored at the origin) holds a valid target pixel (:func:`target_groups_from_point_map`).

The active colour is the target's group (default furniture); every other point is other (black).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..codes import FURNITURE, OTHER
from .groups import GroupLike, group_id
from .preprocess import grid_size_for
from .voxel import voxel_lookup


def _target_group(group: GroupLike) -> int:
    g = group_id(group, "target group")
    if g == OTHER:
        raise ValueError("the target's group must be furniture, wall or opening, not other")
    return g


def target_groups_from_indices(num_points: int, indices: np.ndarray, group: GroupLike = FURNITURE) -> np.ndarray:
    """(N,) int64 groups: ``group`` at ``indices``, other elsewhere.

    Args:
        num_points: N.
        indices: integer point indices (duplicates allowed) or an (N,) bool mask.
        group: the active group (name or id), not other.

    Raises:
        ValueError: indices out of range, a bool mask of the wrong length, no target points.
    """
    g = _target_group(group)
    idx = np.asarray(indices)
    if idx.dtype == bool:
        if idx.shape != (num_points,):
            raise ValueError(f"target mask has shape {idx.shape}, expected ({num_points},)")
        idx = np.flatnonzero(idx)
    idx = idx.reshape(-1)
    if idx.size and not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"target indices must be integers, got dtype {idx.dtype}")
    bad = (idx < 0) | (idx >= num_points)
    if bad.any():
        raise ValueError(
            f"{int(bad.sum())} target indices are outside 0..{num_points - 1}, e.g. {int(idx[bad][0])}"
        )
    if idx.size == 0:
        raise ValueError("the target has no support points (empty index set)")
    out = np.zeros(num_points, dtype=np.int64)
    out[idx] = g
    return out


def _check_mask(mask: np.ndarray, hw, what: str) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != tuple(hw):
        raise ValueError(f"target mask has shape {m.shape}, expected {tuple(hw)} ({what})")
    if m.dtype != bool:
        if not np.isin(m, (0, 1)).all():
            raise ValueError("target mask must be boolean or 0/1")
        m = m.astype(bool)
    return m


def target_groups_from_pixel_index(
    pixel_index: np.ndarray, mask: np.ndarray, num_points: int, group: GroupLike = FURNITURE
) -> np.ndarray:
    """Target mask in a view whose pixels are scene points -> (N,) int64 groups.

    Args:
        pixel_index: (H, W) int64 scene point of each pixel, -1 where invalid
            (``LiftResult.pixel_index[view]``).
        mask: (H, W) bool target instance mask.
        num_points: N scene points.
        group: the active group.
    """
    pi = np.asarray(pixel_index)
    m = _check_mask(mask, pi.shape, "the reference view's pixel index")
    idx = pi[m & (pi >= 0)]
    if idx.size == 0:
        raise ValueError(f"the target mask ({int(m.sum())} pixels) covers no valid pixel of the reference view")
    return target_groups_from_indices(num_points, idx, group)


def target_groups_from_point_map(
    scene_points: np.ndarray,
    point_map: np.ndarray,
    mask: np.ndarray,
    valid: Optional[np.ndarray] = None,
    voxel_size: Optional[float] = None,
    group: GroupLike = FURNITURE,
) -> np.ndarray:
    """Target mask + aligned point map of a reference view -> (N,) int64 groups of a scene cloud.

    A scene point is a target support point when its voxel holds a valid target pixel.

    Args:
        scene_points: (N, 3) metres, same frame as the point map.
        point_map: (H, W, 3) metres.
        mask: (H, W) bool target instance mask.
        valid: (H, W) bool validity (None: all pixels valid).
        voxel_size: association voxel edge in metres (default 32 m / 1280 = 0.025 m).
        group: the active group.
    """
    sp = np.asarray(scene_points, dtype=np.float64)
    if sp.ndim != 2 or sp.shape[1] != 3 or sp.shape[0] == 0:
        raise ValueError(f"scene points must have shape (N, 3) with N > 0, got {sp.shape}")
    if not np.isfinite(sp).all():
        raise ValueError(f"{int((~np.isfinite(sp).all(axis=1)).sum())} scene points have non-finite coordinates")
    pm = np.asarray(point_map, dtype=np.float64)
    if pm.ndim != 3 or pm.shape[2] != 3:
        raise ValueError(f"point map must have shape (H, W, 3), got {pm.shape}")
    m = _check_mask(mask, pm.shape[:2], "the point map's H, W")
    if valid is not None:
        m = m & _check_mask(valid, pm.shape[:2], "validity mask vs the point map's H, W")
    tgt = pm[m]
    tgt = tgt[np.isfinite(tgt).all(axis=1)]
    if tgt.shape[0] == 0:
        raise ValueError(f"the target mask ({int(np.asarray(mask).astype(bool).sum())} pixels) covers no valid, finite pixel")
    vs = grid_size_for() if voxel_size is None else float(voxel_size)
    if not vs > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size!r}")
    tv = np.unique(np.floor(tgt / vs).astype(np.int64), axis=0)
    sv = np.floor(sp / vs).astype(np.int64)
    hit = voxel_lookup(tv, np.ones(tv.shape[0], dtype=bool), sv, default=False)  # scene voxels in the target set
    if not hit.any():
        raise ValueError("no scene point lies in a voxel of the target mask's pixels (check frames / voxel_size)")
    return target_groups_from_indices(sp.shape[0], hit, group)
