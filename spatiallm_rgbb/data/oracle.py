"""Oracle RGBB groups from a layout in SpatialLM's language (metric units, same frame as the points).

A point is claimed by

* **furniture** when it lies inside an oriented box: ``|R(-angle_z) (p - position)| <= scale / 2 +
  box_margin`` per axis (scale is the full extent, the box is centred at its position, rotated by
  ``angle_z`` radians about +z);
* **opening** (door / window) when it lies on the opening's rectangle in its wall's plane: distance
  to the wall's vertical plane ``<= max(thickness / 2, min_tol) + margin`` (the wall's thickness),
  ``|along - along(position)| <= width / 2 + opening_margin`` along the wall, and
  ``|z - position_z| <= height / 2 + opening_margin``;
* **wall** when it lies on a wall: distance to the wall's vertical plane ``<= max(thickness / 2,
  min_tol) + margin``, along the segment a -> b within ``[-margin, length + margin]``, and between
  the wall's base (``az`` .. ``bz``, interpolated along the segment) minus ``z_margin`` and base +
  height + ``z_margin``;
* **other** (black) otherwise.

Overlaps resolve by ``precedence`` (default opening > furniture > wall): a door leaf inside a
wardrobe's box is an opening; a bookcase against a wall is furniture.

:func:`oracle_labels` also returns which entity won each point (index into
``layout.entities()``: walls, doors, windows, boxes), usable as instance ids for support
manipulation and target-only inputs. Among entities of the winning group, the smallest box, the
nearest wall plane, or the nearest opening plane wins.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

from ..codes import FURNITURE, OPENING, OTHER, WALL
from ..layout import Layout, Wall
from .groups import GroupLike, build_label_map, normalize_class_name, parse_precedence

DEFAULT_MIN_TOL = 0.02
DEFAULT_MARGIN = 0.05


@dataclass
class OracleResult:
    """Per-point oracle labels (N points).

    Attributes:
        groups: (N,) int64 group ids.
        entity: (N,) int64 index into ``layout.entities()`` of the entity that gave the point its
            group, -1 for other.
        claims: {group id -> (N,) bool} every point each group claims, before precedence.
        warnings: notes about entities that could not be used (e.g. a door whose wall is missing).
    """

    groups: np.ndarray
    entity: np.ndarray
    claims: Dict[int, np.ndarray]
    warnings: List[str] = field(default_factory=list)


def _check_points(points: np.ndarray, where: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{where}: points must have shape (N, 3), got {p.shape}")
    if p.shape[0] == 0:
        raise ValueError(f"{where}: the point cloud is empty (0 points)")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise ValueError(
            f"{where}: {int(bad.sum())} of {p.shape[0]} points have non-finite coordinates "
            f"(first at row {int(np.flatnonzero(bad)[0])})"
        )
    return p


def _looks_discretized(layout: Layout) -> bool:
    vals = []
    for e in layout.entities():
        for k, v in vars(e).items():
            if k not in ("id", "wall_id", "class_name"):
                vals.append(v)
    return bool(vals) and all(isinstance(v, int) for v in vals) and max(vals) > 32


def box_mask(points: np.ndarray, center: Sequence[float], scale: Sequence[float], angle_z: float,
             margin: float = 0.0) -> np.ndarray:
    """(N,) bool: points inside a box rotated by ``angle_z`` rad about +z (scale = full extents, m)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)[None, :]
    c, s = math.cos(angle_z), math.sin(angle_z)
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    half = 0.5 * np.abs(np.asarray(scale, dtype=np.float64)) + margin
    return (np.abs(lx) <= half[0]) & (np.abs(ly) <= half[1]) & (np.abs(d[:, 2]) <= half[2])


def wall_frame(points: np.ndarray, wall: Wall):
    """Points in a wall's frame.

    Returns:
        ``(along (N,), dist (N,), base (N,), length)``: metres along a -> b from a, horizontal distance
        to the wall's vertical plane, the wall's base height at that ``along`` (az .. bz, clamped),
        and the wall's horizontal length. A zero-length wall has ``along = 0`` and ``dist`` = distance
        to a.
    """
    p = np.asarray(points, dtype=np.float64)
    a = np.array([float(wall.ax), float(wall.ay)])
    b = np.array([float(wall.bx), float(wall.by)])
    length = float(np.hypot(*(b - a)))
    rel = p[:, :2] - a[None, :]
    if length < 1e-9:
        along = np.zeros(p.shape[0])
        dist = np.hypot(rel[:, 0], rel[:, 1])
        t = np.zeros(p.shape[0])
    else:
        u = (b - a) / length
        along = rel @ u
        dist = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])
        t = np.clip(along / length, 0.0, 1.0)
    base = float(wall.az) + t * (float(wall.bz) - float(wall.az))
    return along, dist, base, length


def _plane_tol(wall: Wall, min_tol: float, margin: float) -> float:
    return max(0.5 * abs(float(wall.thickness)), min_tol) + margin


def oracle_labels(
    points: np.ndarray,
    layout: Layout,
    precedence: Union[str, Sequence[GroupLike], None] = None,
    min_tol: float = DEFAULT_MIN_TOL,
    margin: float = DEFAULT_MARGIN,
    z_margin: float = 0.0,
    opening_margin: float = 0.0,
    box_margin: float = 0.0,
    box_label_map: Optional[Mapping[str, GroupLike]] = None,
    where: str = "point cloud",
) -> OracleResult:
    """Label every point from a metric layout (see the module docstring for the rules).

    Args:
        points: (N, 3) xyz in metres, same frame as the layout.
        layout: a :class:`~spatiallm_rgbb.layout.Layout` in metres (undiscretize model output first).
        precedence: overlap precedence, highest first (default opening, furniture, wall).
        min_tol: smallest half-thickness (m) used for wall planes.
        margin: metres added to the plane tolerance and to both ends of a wall segment.
        z_margin: metres added below a wall's base and above its top.
        opening_margin: metres added around an opening's width x height rectangle.
        box_margin: metres added to each half-extent of the boxes.
        box_label_map: None: every box is furniture. Otherwise {class name -> group} (plus the
            out-of-the-box names); boxes whose class is unknown raise, boxes mapped to other claim nothing.
        where: a name for error messages.
    """
    p = _check_points(points, where)
    n = p.shape[0]
    order = parse_precedence(precedence)
    if _looks_discretized(layout):
        raise ValueError(
            f"{layout.source or 'layout'}: every value is an integer and some exceed 32: this looks like "
            "discretized model output (bins); undiscretize it to metres first"
        )
    for name, v in (("min_tol", min_tol), ("margin", margin), ("z_margin", z_margin),
                    ("opening_margin", opening_margin), ("box_margin", box_margin)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a non-negative number of metres, got {v!r}")

    entities = layout.entities()
    index_of = {id(e): i for i, e in enumerate(entities)}
    notes: List[str] = []
    claims = {g: np.zeros(n, dtype=bool) for g in (FURNITURE, WALL, OPENING)}
    best_entity = {g: np.full(n, -1, dtype=np.int64) for g in (FURNITURE, WALL, OPENING)}
    best_score = {g: np.full(n, np.inf) for g in (FURNITURE, WALL, OPENING)}

    def claim(g: int, mask: np.ndarray, score: np.ndarray, entity) -> None:
        better = mask & (score < best_score[g])
        best_score[g][better] = score[better]
        best_entity[g][better] = index_of[id(entity)]
        claims[g] |= mask

    for w in layout.walls:
        along, dist, base, length = wall_frame(p, w)
        tol = _plane_tol(w, min_tol, margin)
        m = (dist <= tol) & (along >= -margin) & (along <= length + margin)
        m &= (p[:, 2] >= base - z_margin) & (p[:, 2] <= base + abs(float(w.height)) + z_margin)
        claim(WALL, m, dist, w)

    walls = layout.wall_lookup()
    for o in layout.doors + layout.windows:
        w = walls.get(o.wall_id)
        if w is None:
            msg = f"{o.entity_label}_{o.id} refers to wall_{o.wall_id}, which is not in the layout: ignored"
            notes.append(msg)
            warnings.warn(msg, stacklevel=2)
            continue
        along, dist, _, length = wall_frame(p, w)
        c = o.center
        if length < 1e-9:
            along_c = 0.0
        else:
            u = np.array([float(w.bx) - float(w.ax), float(w.by) - float(w.ay)]) / length
            along_c = float((c[:2] - np.array([float(w.ax), float(w.ay)])) @ u)
        m = dist <= _plane_tol(w, min_tol, margin)
        m &= np.abs(along - along_c) <= 0.5 * abs(float(o.width)) + opening_margin
        m &= np.abs(p[:, 2] - c[2]) <= 0.5 * abs(float(o.height)) + opening_margin
        claim(OPENING, m, dist, o)

    lut = build_label_map(box_label_map) if box_label_map is not None else None
    if lut is not None:
        unknown = sorted({b.class_name for b in layout.bboxes if normalize_class_name(b.class_name) not in lut})
        if unknown:
            raise ValueError(
                f"{layout.source or 'layout'}: box classes not in the box label map: {unknown}; "
                "add them ({class: 'furniture' | 'wall' | 'opening' | 'other'})"
            )
    for bx in layout.bboxes:
        g = FURNITURE if lut is None else lut[normalize_class_name(bx.class_name)]
        if g == OTHER:
            continue
        m = box_mask(p, bx.center, bx.scale, float(bx.angle_z), box_margin)
        vol = float(np.prod(bx.scale))
        claim(g, m, np.full(n, vol), bx)

    groups = np.zeros(n, dtype=np.int64)
    entity = np.full(n, -1, dtype=np.int64)
    for g in reversed(order):
        groups[claims[g]] = g
        entity[claims[g]] = best_entity[g][claims[g]]
    return OracleResult(groups=groups, entity=entity, claims=claims, warnings=notes)


def oracle_groups(points: np.ndarray, layout: Layout, **kwargs) -> np.ndarray:
    """(N,) int64 oracle group ids; keyword arguments as :func:`oracle_labels`."""
    return oracle_labels(points, layout, **kwargs).groups


def oracle_from_text(
    points: np.ndarray,
    text: str,
    source: Optional[str] = None,
    discretized_num_bins: Optional[int] = None,
    **kwargs,
) -> OracleResult:
    """Parse layout text (unparsable lines warn with their line number) and label the points.

    Args:
        points: (N, 3) metres.
        text: SpatialLM layout text in metres, or in bins when ``discretized_num_bins`` is given
            (then it is undiscretized with that num_bins first).
        source: the file name, for warnings and errors.
        **kwargs: as :func:`oracle_labels`.
    """
    layout = Layout.from_text(text, source=source)
    if discretized_num_bins is not None:
        for e in layout.entities():
            e.undiscretize(int(discretized_num_bins))
    res = oracle_labels(points, layout, **kwargs)
    res.warnings = [f"{source or '<layout text>'}:{w.line_number}: {w.reason}" for w in layout.warnings] + res.warnings
    return res
