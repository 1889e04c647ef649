"""Oracle RGBB groups from a layout in SpatialLM's language (metric units, same frame as the points).

Scanned points lie on an object's surfaces and, with sensor noise and annotation error, a few cm on
either side of them. Every entity therefore makes two kinds of claim:

* an **exact** claim: the point lies on the entity's annotated geometry (up to ``min_tol``);
* a **tolerance** claim: it lies within the entity's margin (``margin`` / ``z_margin`` for walls,
  ``opening_margin`` for doors and windows, ``box_margin`` for boxes).

The geometry per kind:

* **furniture** (a box): exact ``|R(-angle_z) (p - position)| <= scale / 2`` per axis (scale is the
  full extent, the box is centred at its position, rotated by ``angle_z`` radians about +z);
  tolerance: the same with ``scale / 2 + box_margin``;
* **opening** (door / window) on its wall's plane: distance to the wall's vertical plane ``<=
  max(thickness / 2, min_tol) + min_tol`` (exact) or ``+ margin`` (tolerance), ``|along -
  along(position)| <= width / 2`` and ``|z - position_z| <= height / 2`` (exact; ``+ opening_margin``
  for the tolerance claim);
* **wall**: exact on the wall's surface layer: within ``min_tol`` of the wall's solid (the
  thickness x length x height slab between its faces, with square end caps: it reaches half a
  thickness past each end point, which closes the corners) but not deeper than ``min_tol`` inside it;
  tolerance: distance to the vertical plane ``<= max(thickness / 2, min_tol) + margin``, along the
  segment a -> b within ``[-cap - margin, length + cap + margin]`` (cap = half the thickness), between the wall's base (``az`` .. ``bz``,
  interpolated along the segment) minus ``z_margin`` and base + height + ``z_margin``; within
  ``floor_band`` of its base or its top the tolerance claim reaches only ``min_tol`` beyond the
  faces (the floor and the ceiling meet the wall there);
* **other** (black) otherwise.

Resolution: an exact claim beats a tolerance claim; among claims of the same kind, ``precedence``
decides (default opening > furniture > wall): a door leaf inside a wardrobe's box is an opening, a
bookcase against a wall is furniture, while a wall point just outside that bookcase's box stays
wall. Finally the **floor**: points within ``floor_band`` of the floor level (the lowest wall base
of the layout; no walls, no floor rule) are other, whatever claims them: the floor under a table,
between its legs, and the floor at a door's threshold are floor, not furniture or opening
(``floor_band=0`` turns the rule off).

Defaults (:data:`DEFAULT_MARGIN` ...) suit scans with about 1 cm of noise: on noisy synthetic
scenes (:mod:`spatiallm_rgbb.synth`, noise 8 mm) the oracle agrees with the generator's own
per-point labels on about 98 % of points (``benchmarks/oracle_agreement.py``).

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

#: Surface layer half-thickness (m) of the exact claims; also the smallest wall half-thickness.
DEFAULT_MIN_TOL = 0.02
#: Walls: metres added to the plane tolerance and to both ends of a wall segment.
DEFAULT_MARGIN = 0.05
#: Walls: metres added below a wall's base and above its top.
DEFAULT_Z_MARGIN = 0.03
#: Doors and windows: metres added around the width x height rectangle.
DEFAULT_OPENING_MARGIN = 0.03
#: Boxes: metres added to each half-extent (scanned surfaces lie on and just outside the box).
DEFAULT_BOX_MARGIN = 0.03
#: Floor: points this close (m) to the floor level are floor (other).
DEFAULT_FLOOR_BAND = 0.02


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


def _check_layout_finite(layout: Layout) -> None:
    """Refuse NaN / inf numbers in a layout (a point could never match such an entity, silently)."""
    bad = []
    for e in layout.entities():
        fields = [k for k, v in vars(e).items() if k not in ("id", "wall_id", "class_name")
                  and isinstance(v, (int, float)) and not math.isfinite(float(v))]
        if fields:
            bad.append(f"{e.entity_label}_{e.id} ({', '.join(fields)})")
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise ValueError(
            f"{layout.source or 'layout'}: {len(bad)} entities have non-finite numbers (NaN or inf): {shown}; "
            "expected finite metres / radians"
        )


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


class _Claims:
    """Per-group exact and tolerance claims with the best entity per point (see the module docstring)."""

    def __init__(self, n: int, index_of: Dict[int, int]):
        self.index_of = index_of
        self.exact = {g: np.zeros(n, dtype=bool) for g in (FURNITURE, WALL, OPENING)}
        self.tol = {g: np.zeros(n, dtype=bool) for g in (FURNITURE, WALL, OPENING)}
        self.entity = {g: np.full(n, -1, dtype=np.int64) for g in (FURNITURE, WALL, OPENING)}
        self.score = {g: np.full(n, np.inf) for g in (FURNITURE, WALL, OPENING)}

    def add(self, g: int, exact: np.ndarray, tol: np.ndarray, score: np.ndarray, entity) -> None:
        """Record an entity's claims (``exact`` is a subset of ``tol`` after this); lower score wins the entity."""
        tol = tol | exact
        better = tol & (score < self.score[g])
        self.score[g][better] = score[better]
        self.entity[g][better] = self.index_of[id(entity)]
        self.exact[g] |= exact
        self.tol[g] |= tol

    def resolve(self, order: Sequence[int], floor: np.ndarray):
        """(groups, entity): exact claims by precedence, then tolerance claims on the rest, then the floor."""
        n = floor.shape[0]
        groups = np.zeros(n, dtype=np.int64)
        entity = np.full(n, -1, dtype=np.int64)
        taken = np.zeros(n, dtype=bool)
        for kind in (self.exact, self.tol):
            for g in order:
                m = kind[g] & ~taken
                groups[m] = g
                entity[m] = self.entity[g][m]
                taken |= m
        groups[floor] = OTHER
        entity[floor] = -1
        return groups, entity


def _claim_walls(p: np.ndarray, layout: Layout, c: _Claims, min_tol: float, margin: float,
                 z_margin: float, floor_band: float) -> None:
    z = p[:, 2]
    for w in layout.walls:
        along, dist, base, length = wall_frame(p, w)
        half = max(0.5 * abs(float(w.thickness)), min_tol)
        top = base + abs(float(w.height))
        cap = half  # square end caps: the solid reaches half a thickness past each end point (closes corners)
        grown = (dist <= half + min_tol) & (along >= -cap - min_tol) & (along <= length + cap + min_tol)
        grown &= (z >= base - min_tol) & (z <= top + min_tol)
        core = (dist < half - min_tol) & (along > -cap + min_tol) & (along < length + cap - min_tol)
        core &= (z > base + min_tol) & (z < top - min_tol)
        tol = (dist <= half + margin) & (along >= -cap - margin) & (along <= length + cap + margin)
        tol &= (z >= base - z_margin) & (z <= top + z_margin)
        near_floor_or_top = (z < base + floor_band) | (z > top - floor_band)
        tol &= ~near_floor_or_top | (dist <= half + min_tol)
        c.add(WALL, grown & ~core, tol, dist, w)


def _claim_openings(p: np.ndarray, layout: Layout, c: _Claims, min_tol: float, margin: float,
                    opening_margin: float, notes: List[str]) -> None:
    walls = layout.wall_lookup()
    for o in layout.doors + layout.windows:
        w = walls.get(o.wall_id)
        if w is None:
            msg = f"{o.entity_label}_{o.id} refers to wall_{o.wall_id}, which is not in the layout: ignored"
            notes.append(msg)
            warnings.warn(msg, stacklevel=3)
            continue
        along, dist, _, length = wall_frame(p, w)
        ctr = o.center
        if length < 1e-9:
            along_c = 0.0
        else:
            u = np.array([float(w.bx) - float(w.ax), float(w.by) - float(w.ay)]) / length
            along_c = float((ctr[:2] - np.array([float(w.ax), float(w.ay)])) @ u)
        half = max(0.5 * abs(float(w.thickness)), min_tol)
        du = np.abs(along - along_c) - 0.5 * abs(float(o.width))
        dz = np.abs(p[:, 2] - ctr[2]) - 0.5 * abs(float(o.height))
        tol = (dist <= half + margin) & (du <= opening_margin) & (dz <= opening_margin)
        # exact: in the rectangle, or just outside it but nearer its edge than the wall's faces (a jamb or
        # lintel point that noise pushed out; a wall face point beside the hole stays with the wall)
        exact = (dist <= half + min_tol) & (np.maximum(du, dz) < np.maximum(np.abs(dist - half), 0.0))
        exact |= (dist <= half + min_tol) & (du <= 0) & (dz <= 0)
        exact &= tol
        c.add(OPENING, exact, tol, dist, o)


def _claim_boxes(p: np.ndarray, layout: Layout, c: _Claims, box_margin: float,
                 box_label_map: Optional[Mapping[str, GroupLike]]) -> None:
    lut = build_label_map(box_label_map) if box_label_map is not None else None
    if lut is not None:
        unknown = sorted({b.class_name for b in layout.bboxes if normalize_class_name(b.class_name) not in lut})
        if unknown:
            raise ValueError(
                f"{layout.source or 'layout'}: box classes not in the box label map: {unknown}; "
                "add them ({class: 'furniture' | 'wall' | 'opening' | 'other'})"
            )
    n = p.shape[0]
    for bx in layout.bboxes:
        g = FURNITURE if lut is None else lut[normalize_class_name(bx.class_name)]
        if g == OTHER:
            continue
        exact = box_mask(p, bx.center, bx.scale, float(bx.angle_z))
        tol = box_mask(p, bx.center, bx.scale, float(bx.angle_z), box_margin) if box_margin > 0 else exact
        c.add(g, exact, tol, np.full(n, float(np.prod(np.abs(bx.scale)))), bx)


def floor_level(layout: Layout) -> Optional[float]:
    """The layout's floor height (m): the lowest wall base, None without walls."""
    bases = [min(float(w.az), float(w.bz)) for w in layout.walls]
    return min(bases) if bases else None


def oracle_labels(
    points: np.ndarray,
    layout: Layout,
    precedence: Union[str, Sequence[GroupLike], None] = None,
    min_tol: float = DEFAULT_MIN_TOL,
    margin: float = DEFAULT_MARGIN,
    z_margin: float = DEFAULT_Z_MARGIN,
    opening_margin: float = DEFAULT_OPENING_MARGIN,
    box_margin: float = DEFAULT_BOX_MARGIN,
    floor_band: float = DEFAULT_FLOOR_BAND,
    box_label_map: Optional[Mapping[str, GroupLike]] = None,
    where: str = "point cloud",
) -> OracleResult:
    """Label every point from a metric layout (see the module docstring for the rules).

    Args:
        points: (N, 3) xyz in metres, same frame as the layout.
        layout: a :class:`~spatiallm_rgbb.layout.Layout` in metres (undiscretize model output first).
        precedence: overlap precedence, highest first (default opening, furniture, wall).
        min_tol: surface layer (m) of the exact claims; smallest half-thickness used for wall planes.
        margin: metres added to the plane tolerance and to both ends of a wall segment.
        z_margin: metres added below a wall's base and above its top.
        opening_margin: metres added around an opening's width x height rectangle.
        box_margin: metres added to each half-extent of the boxes.
        floor_band: points within this many metres of the floor level are other (0: no floor rule).
        box_label_map: None: every box is furniture. Otherwise {class name -> group} (plus the
            out-of-the-box names); boxes whose class is unknown raise, boxes mapped to other claim nothing.
        where: a name for error messages.

    Returns:
        An :class:`OracleResult`; ``claims`` holds every group's exact and tolerance claims together.
    """
    p = _check_points(points, where)
    order = parse_precedence(precedence)
    _check_layout_finite(layout)
    if _looks_discretized(layout):
        raise ValueError(
            f"{layout.source or 'layout'}: every value is an integer and some exceed 32: this looks like "
            "discretized model output (bins); undiscretize it to metres first"
        )
    for name, v in (("min_tol", min_tol), ("margin", margin), ("z_margin", z_margin),
                    ("opening_margin", opening_margin), ("box_margin", box_margin), ("floor_band", floor_band)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not (
                np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a non-negative number of metres, got {v!r}")

    notes: List[str] = []
    c = _Claims(p.shape[0], {id(e): i for i, e in enumerate(layout.entities())})
    _claim_walls(p, layout, c, min_tol, margin, z_margin, floor_band)
    _claim_openings(p, layout, c, min_tol, margin, opening_margin, notes)
    _claim_boxes(p, layout, c, box_margin, box_label_map)
    fl = floor_level(layout)
    floor = np.zeros(p.shape[0], dtype=bool)
    if fl is not None and floor_band > 0:
        floor = np.abs(p[:, 2] - fl) <= floor_band
    groups, entity = c.resolve(order, floor)
    return OracleResult(groups=groups, entity=entity, claims=dict(c.tol), warnings=notes)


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
