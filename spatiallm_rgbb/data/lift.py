"""RGBB lifted from 2D masks through aligned point maps (VGGT-style: every valid pixel is a 3D point).

Per view: an aligned point map (H, W, 3) in metres (all views in one world frame), a validity
mask (H, W), and furniture / wall / opening masks (H, W) bool, optionally an image (H, W, 3) on
the 0..255 scale.

Rules, in order:

1. Mutual exclusivity per view. A valid pixel claimed by several masks is given to the
   highest-precedence claiming group (default opening > furniture > wall; ``exclusivity=
   "precedence"``), or gives no foreground support at all (``exclusivity="drop"``). The number of
   such pixels per view is reported (``LiftResult.num_conflicts``).
2. Association. The pixels of all views are fused on a voxel grid of edge ``voxel_size`` metres
   anchored at the world origin (voxel = ``floor(xyz / voxel_size)``): all valid pixels that fall in
   one voxel are one scene point, placed at the mean of their xyz (colour: the rounded mean colour).
3. Support. Each scene point counts, over all views, the pixels of each foreground group
   (``LiftResult.support``, columns furniture, wall, opening).
4. Assignment. The group with the largest support; ties go to the higher-precedence group; no
   foreground support (or less than ``min_support``) -> other (black).

The result does not depend on the order of the views: the pixel records are put in a canonical
order (sorted by voxel, xyz, colour and group) before any floating-point reduction, and scene
points come out in lexicographic voxel order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Union

import numpy as np

from ..codes import FURNITURE, OPENING, OTHER, WALL
from .groups import GroupLike, parse_precedence, precedence_rank
from .preprocess import grid_size_for
from .voxel import unique_voxels

EXCLUSIVITY_RULES = ("precedence", "drop")


@dataclass
class View:
    """One view: aligned point map, validity, the three group masks, optional image.

    Attributes:
        point_map: (H, W, 3) xyz in metres, world frame shared by all views.
        valid: (H, W) bool; None means every pixel is valid.
        furniture, wall, opening: (H, W) bool masks; None means empty.
        image: (H, W, 3) colours 0..255, optional (all views or none).
        name: a name for error messages.
    """

    point_map: np.ndarray
    valid: Optional[np.ndarray] = None
    furniture: Optional[np.ndarray] = None
    wall: Optional[np.ndarray] = None
    opening: Optional[np.ndarray] = None
    image: Optional[np.ndarray] = None
    name: Optional[str] = None


@dataclass
class LiftResult:
    """Fused scene points and their lifted groups (M points).

    Attributes:
        points: (M, 3) float64 metres (mean xyz of the pixels in each voxel).
        colors: (M, 3) uint8 rounded mean colour, or None when no view has an image.
        groups: (M,) int64 group ids.
        support: (M, 3) int64 pixel counts per foreground group (furniture, wall, opening).
        num_pixels: (M,) int64 valid pixels fused into each point.
        voxels: (M, 3) int64 voxel coordinates (floor(xyz / voxel_size)).
        voxel_size: metres.
        pixel_index: per view (in the order given), (H, W) int64 scene point of each pixel, -1 where invalid.
        num_conflicts: per view, valid pixels claimed by more than one mask.
    """

    points: np.ndarray
    colors: Optional[np.ndarray]
    groups: np.ndarray
    support: np.ndarray
    num_pixels: np.ndarray
    voxels: np.ndarray
    voxel_size: float
    pixel_index: List[np.ndarray] = field(default_factory=list)
    num_conflicts: List[int] = field(default_factory=list)


def _view_name(view: View, i: int) -> str:
    return view.name if view.name else f"view {i}"


def _mask(view: View, attr: str, hw, i: int) -> np.ndarray:
    m = getattr(view, attr)
    if m is None:
        return np.zeros(hw, dtype=bool)
    a = np.asarray(m)
    if a.shape != hw:
        raise ValueError(
            f"{_view_name(view, i)}: {attr} mask has shape {a.shape}, expected {hw} (the point map's H, W)"
        )
    if a.dtype != bool:
        if not np.isin(a, (0, 1)).all():
            raise ValueError(f"{_view_name(view, i)}: {attr} mask must be boolean or 0/1, got values "
                             f"{np.unique(a)[:5].tolist()}")
        a = a.astype(bool)
    return a


def exclusive_groups(
    furniture: np.ndarray, wall: np.ndarray, opening: np.ndarray,
    exclusivity: str = "precedence",
    precedence: Union[str, Sequence[GroupLike], None] = None,
):
    """Per-pixel masks -> one group per pixel (mutual exclusivity rule of the module docstring).

    Args:
        furniture, wall, opening: (...) bool masks of one shape.
        exclusivity: ``"precedence"`` or ``"drop"``.
        precedence: foreground precedence, highest first.

    Returns:
        ``(groups (...) int64, conflicts (...) bool)``: conflicts marks pixels claimed by >1 mask.
    """
    if exclusivity not in EXCLUSIVITY_RULES:
        raise ValueError(f"exclusivity must be one of {EXCLUSIVITY_RULES}, got {exclusivity!r}")
    masks = {FURNITURE: furniture, WALL: wall, OPENING: opening}
    nclaim = furniture.astype(np.int64) + wall.astype(np.int64) + opening.astype(np.int64)
    conflicts = nclaim > 1
    out = np.zeros(furniture.shape, dtype=np.int64)
    for g in reversed(parse_precedence(precedence)):
        out[masks[g]] = g
    if exclusivity == "drop":
        out[conflicts] = OTHER
    return out, conflicts


def _view_pixels(v: View, i: int, exclusivity: str, precedence) -> tuple:
    """One view's valid pixels: ``(xyz (k, 3), group (k,), rgb (k, 3) or None, flat pixel index (k,), (H, W),
    conflicting valid pixels)``."""
    pm = np.asarray(v.point_map, dtype=np.float64)
    if pm.ndim != 3 or pm.shape[2] != 3:
        raise ValueError(f"{_view_name(v, i)}: point map must have shape (H, W, 3), got {pm.shape}")
    hw = pm.shape[:2]
    valid = np.ones(hw, dtype=bool) if v.valid is None else _mask(v, "valid", hw, i)
    bad = valid & ~np.isfinite(pm).all(axis=2)
    if bad.any():
        raise ValueError(
            f"{_view_name(v, i)}: {int(bad.sum())} valid pixels have non-finite xyz "
            f"(first at pixel {tuple(int(x) for x in np.argwhere(bad)[0])}); mark them invalid"
        )
    grp, conf = exclusive_groups(
        _mask(v, "furniture", hw, i), _mask(v, "wall", hw, i), _mask(v, "opening", hw, i),
        exclusivity, precedence,
    )
    sel = np.flatnonzero(valid.reshape(-1))
    rgb = None
    if v.image is not None:
        img = np.asarray(v.image)
        if img.shape != hw + (3,):
            raise ValueError(f"{_view_name(v, i)}: image has shape {img.shape}, expected {hw + (3,)}")
        rgb = img.reshape(-1, 3)[sel].astype(np.float64)
    return pm.reshape(-1, 3)[sel], grp.reshape(-1)[sel], rgb, sel, hw, int((conf & valid).sum())


def _fuse(xyz: np.ndarray, grp: np.ndarray, rgb: Optional[np.ndarray], inverse: np.ndarray) -> tuple:
    """``(points (m, 3), colours (m, 3) uint8 or None, pixels per voxel (m,))``: each voxel's mean pixel, summed in
    a canonical order of the pixel records (by voxel, then xyz, colour, group), so the view order does not matter."""
    cols = [grp] + ([rgb[:, 2], rgb[:, 1], rgb[:, 0]] if rgb is not None else []) + \
        [xyz[:, 2], xyz[:, 1], xyz[:, 0], inverse]
    order = np.lexsort(cols)
    inv_s = inverse[order]
    starts = np.flatnonzero(np.r_[True, inv_s[1:] != inv_s[:-1]])
    num_pixels = np.diff(np.r_[starts, len(inv_s)]).astype(np.int64)
    points = np.add.reduceat(xyz[order], starts, axis=0) / num_pixels[:, None]
    colors = None
    if rgb is not None:
        colors = np.clip(np.rint(np.add.reduceat(rgb[order], starts, axis=0) / num_pixels[:, None]), 0, 255)
        colors = colors.astype(np.uint8)
    return points, colors, num_pixels


def lift_views(
    views: Sequence[View],
    voxel_size: Optional[float] = None,
    exclusivity: str = "precedence",
    precedence: Union[str, Sequence[GroupLike], None] = None,
    min_support: int = 1,
) -> LiftResult:
    """Fuse views into scene points and assign each point its lifted group.

    Args:
        views: one or more :class:`View`.
        voxel_size: fusion voxel edge in metres (default the host grid, 32 m / 1280 = 0.025 m).
        exclusivity: per-view rule for pixels claimed by several masks, ``"precedence"`` or ``"drop"``.
        precedence: foreground precedence for exclusivity and ties, highest first.
        min_support: fewest foreground pixels a point needs to get a foreground group (>= 1).

    Raises:
        ValueError: no views, no valid pixels, shape mismatches, non-finite xyz at valid pixels,
            images on some views only.
    """
    if len(views) == 0:
        raise ValueError("lift_views: no views given")
    vs = grid_size_for() if voxel_size is None else float(voxel_size)
    if not np.isfinite(vs) or vs <= 0:
        raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size!r}")
    if int(min_support) < 1:
        raise ValueError(f"min_support must be >= 1, got {min_support}")
    parse_precedence(precedence)
    has_img = [v.image is not None for v in views]
    if any(has_img) and not all(has_img):
        missing = [_view_name(v, i) for i, v in enumerate(views) if v.image is None]
        raise ValueError(f"images are given for some views only; missing for {missing}")

    pixels = [_view_pixels(v, i, exclusivity, precedence) for i, v in enumerate(views)]
    xyz = np.concatenate([px[0] for px in pixels], axis=0)
    grp = np.concatenate([px[1] for px in pixels], axis=0)
    rgb = np.concatenate([px[2] for px in pixels], axis=0) if pixels[0][2] is not None else None
    if xyz.shape[0] == 0:
        raise ValueError(f"lift_views: none of the {len(views)} views has a valid pixel")
    if rgb is not None and ((rgb < 0).any() or (rgb > 255).any() or not np.isfinite(rgb).all()):
        raise ValueError("view images must hold colours on the 0..255 scale")

    voxels, inverse = unique_voxels(np.floor(xyz / vs).astype(np.int64))
    points, colors, num_pixels = _fuse(xyz, grp, rgb, inverse)
    counts = np.bincount(inverse * 4 + grp, minlength=voxels.shape[0] * 4).reshape(voxels.shape[0], 4)
    support = counts[:, 1:4].astype(np.int64)
    rank = precedence_rank(precedence)
    score = support * 4 + rank[None, 1:4]
    groups = (score.argmax(axis=1) + 1).astype(np.int64)
    groups[support.max(axis=1) < int(min_support)] = OTHER

    pixel_index, offset = [], 0
    for _, _, _, sel, hw, _ in pixels:
        pi = np.full(hw[0] * hw[1], -1, dtype=np.int64)
        pi[sel] = inverse[offset:offset + len(sel)]
        offset += len(sel)
        pixel_index.append(pi.reshape(hw))
    conflicts_l = [px[5] for px in pixels]

    return LiftResult(
        points=points, colors=colors, groups=groups, support=support, num_pixels=num_pixels,
        voxels=voxels, voxel_size=vs, pixel_index=pixel_index, num_conflicts=conflicts_l,
    )
