"""Voxel bookkeeping shared by the lifting, cleanup and grid-sampling steps.

The one rule used everywhere a voxel gets a group from the points in it (:func:`voxel_groups`):

* ``"majority"`` (default): the group with the most points in the voxel; ties go to the group
  with the higher precedence (default opening > furniture > wall > other). A door that shares a
  voxel 50/50 with its wall therefore stays a door.
* ``"precedence"``: any point of a higher-precedence group claims the voxel (a single opening point
  makes the voxel an opening). Never loses a group, but grows thin foreground.
* ``"kept"``: the group of the one point the grid sampler keeps (what a plain per-point attribute
  would get); only meaningful where a kept point is given.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import numpy as np

from .groups import GroupLike, precedence_rank

VOXEL_RULES = ("majority", "precedence", "kept")


def unique_voxels(grid: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Integer voxel coordinates -> their distinct voxels in lexicographic (x, y, z) order.

    Args:
        grid: (N, 3) integer voxel coordinates.

    Returns:
        ``(voxels (M, 3) int64, inverse (N,) int64)`` with ``voxels[inverse] == grid``.
    """
    g = np.ascontiguousarray(np.asarray(grid, dtype=np.int64))
    if g.ndim != 2 or g.shape[1] != 3:
        raise ValueError(f"voxel coordinates must have shape (N, 3), got {g.shape}")
    if g.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64)
    voxels, inverse = np.unique(g, axis=0, return_inverse=True)
    return voxels, inverse.reshape(-1).astype(np.int64)


def voxel_lookup(src_voxels: np.ndarray, src_values: np.ndarray, query_voxels: np.ndarray, default=0) -> np.ndarray:
    """The value of each query voxel among distinct source voxels, ``default`` where a query voxel is absent.

    Args:
        src_voxels: (S, 3) integer voxel coordinates, distinct rows.
        src_values: (S,) values of the source voxels (any dtype ``default`` fits, e.g. int64 or bool).
        query_voxels: (Q, 3) integer voxel coordinates.
        default: the value of a query voxel that is not a source voxel.

    Returns:
        (Q,) array of ``src_values``' dtype.
    """
    src = np.asarray(src_voxels, dtype=np.int64).reshape(-1, 3)
    query = np.asarray(query_voxels, dtype=np.int64).reshape(-1, 3)
    values = np.asarray(src_values)
    if values.shape != (src.shape[0],):
        raise ValueError(f"voxel_lookup: {values.shape} values for {src.shape[0]} source voxels")
    if query.shape[0] == 0:
        return np.zeros(0, dtype=values.dtype)
    _, inv = np.unique(np.concatenate([src, query], axis=0), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    table = np.full(int(inv.max()) + 1, default, dtype=values.dtype)
    table[inv[: src.shape[0]]] = values
    return table[inv[src.shape[0]:]]


def group_counts_per_voxel(inverse: np.ndarray, groups: np.ndarray, num_voxels: int) -> np.ndarray:
    """(M, 4) int64 number of points of each group (other, furniture, wall, opening) per voxel."""
    inv = np.asarray(inverse, dtype=np.int64)
    g = np.asarray(groups, dtype=np.int64)
    if inv.shape != g.shape:
        raise ValueError(f"inverse {inv.shape} and groups {g.shape} must have the same shape (N,)")
    return np.bincount(inv * 4 + g, minlength=num_voxels * 4).reshape(num_voxels, 4)


def pick_by_support(counts: np.ndarray, precedence: Union[str, Sequence[GroupLike], None] = None) -> np.ndarray:
    """The group with the largest count per row, ties to the higher-precedence group.

    Args:
        counts: (M, 4) non-negative integer counts (other, furniture, wall, opening).
        precedence: foreground precedence, highest first (``other`` ranks lowest).

    Returns:
        (M,) int64 group ids.
    """
    c = np.asarray(counts, dtype=np.int64)
    rank = precedence_rank(precedence)
    score = c * 4 + rank[None, :]  # a count difference of 1 outweighs any rank difference (< 4)
    return score.argmax(axis=1).astype(np.int64)


def pick_by_precedence(counts: np.ndarray, precedence: Union[str, Sequence[GroupLike], None] = None) -> np.ndarray:
    """The highest-precedence group present per row (``other`` only where no foreground point is)."""
    c = np.asarray(counts, dtype=np.int64)
    rank = precedence_rank(precedence)
    score = np.where(c > 0, rank[None, :] + 1, 0)
    return score.argmax(axis=1).astype(np.int64)


def voxel_groups(
    inverse: np.ndarray,
    groups: np.ndarray,
    num_voxels: int,
    rule: str = "majority",
    precedence: Union[str, Sequence[GroupLike], None] = None,
    kept_index: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """One group per voxel from the groups of the points in it (see the module docstring).

    Args:
        inverse: (N,) voxel index of each point.
        groups: (N,) group id of each point.
        num_voxels: M.
        rule: ``"majority"``, ``"precedence"`` or ``"kept"``.
        precedence: foreground precedence, highest first.
        kept_index: (M,) the point kept per voxel (needed by ``"kept"``).

    Returns:
        ``(voxel_groups (M,) int64, counts (M, 4) int64)``.
    """
    if rule not in VOXEL_RULES:
        raise ValueError(f"voxel rule must be one of {VOXEL_RULES}, got {rule!r}")
    counts = group_counts_per_voxel(inverse, groups, num_voxels)
    if rule == "majority":
        return pick_by_support(counts, precedence), counts
    if rule == "precedence":
        return pick_by_precedence(counts, precedence), counts
    if kept_index is None:
        raise ValueError("voxel rule 'kept' needs the kept point of each voxel")
    return np.asarray(groups, dtype=np.int64)[np.asarray(kept_index, dtype=np.int64)], counts


def fnv_hash(grid: np.ndarray) -> np.ndarray:
    """The 64-bit FNV-style hash the SpatialLM / Pointcept grid sampler keys voxels by.

    Starting from the FNV-64 offset basis, for each of the 3 coordinates: multiply by the FNV-64
    prime, then xor the coordinate (as uint64). Wrap-around arithmetic is intended.

    Args:
        grid: (N, 3) non-negative integer voxel coordinates.

    Returns:
        (N,) uint64 keys.
    """
    g = np.asarray(grid).astype(np.uint64)
    h = np.full(g.shape[0], 14695981039346656037, dtype=np.uint64)
    prime = np.uint64(1099511628211)
    with np.errstate(over="ignore"):
        for j in range(g.shape[1]):
            h = h * prime
            h = h ^ g[:, j]
    return h
