"""Furniture: a catalog of SpatialLM classes, part shapes, arrangements and non-overlapping placement.

A box is a z-rotated :class:`BoxGeom` standing on the floor (metres, radians). Its local frame has
+x along its width (``scale_x``), +y towards its front (``scale_y``), z up. Arrangements ("groups")
are laid out in a group frame and placed against a wall or free-standing; packed arrangements
(chairs around a table, nightstands beside a bed, rows of cabinets) have touching instances.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .config import SceneConfig
from .geometry import box_footprint, rot2, wrap_angle

#: class -> (width range, depth range, height range) in metres, and part shape.
CATALOG: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float], str]] = {
    "sofa": ((1.5, 2.4), (0.8, 1.0), (0.7, 0.95), "sofa"),
    "bed": ((1.2, 1.9), (1.9, 2.2), (0.5, 1.1), "bed"),
    "chair": ((0.42, 0.56), (0.42, 0.56), (0.8, 1.0), "chair"),
    "dining_table": ((1.1, 2.0), (0.75, 1.0), (0.72, 0.78), "table"),
    "cabinet": ((0.5, 1.2), (0.4, 0.6), (0.8, 2.0), "solid"),
    "nightstand": ((0.4, 0.6), (0.35, 0.5), (0.45, 0.65), "solid"),
    "wardrobe": ((0.9, 2.0), (0.55, 0.65), (1.8, 2.3), "solid"),
    "tv_cabinet": ((1.2, 2.2), (0.35, 0.5), (0.4, 0.6), "solid"),
    "coffee_table": ((0.8, 1.3), (0.5, 0.8), (0.35, 0.48), "table"),
    "side_table": ((0.4, 0.6), (0.4, 0.6), (0.45, 0.65), "table"),
    "dresser": ((0.8, 1.5), (0.4, 0.55), (0.75, 1.1), "solid"),
    "stool": ((0.3, 0.45), (0.3, 0.45), (0.4, 0.75), "stool"),
    "refrigerator": ((0.6, 0.9), (0.6, 0.75), (1.7, 2.0), "solid"),
}

#: The furniture classes the generator uses (SpatialLM spelling, underscores).
FURNITURE_CLASSES: tuple[str, ...] = tuple(CATALOG)

_TOUCH_TOL = 0.006  # m of overlap tolerated between boxes (1 cm rounding of touching boxes)
_CONTAIN_TOL = 0.01  # m a box may reach past the free floor (1 cm rounding)
_DOOR_CLEARANCE = 0.6  # m kept free in front of each door on both sides


@dataclass
class BoxGeom:
    """A furniture instance: centre (m), ``angle`` (rad, SpatialLM's canonical range), full extents (m).

    ``yaw`` is the box frame's actual rotation (``angle`` plus a multiple of pi or pi/2: the same box),
    used to lay out the parts; ``group`` indexes the arrangement it belongs to."""

    class_name: str
    center: tuple[float, float, float]
    angle: float
    size: tuple[float, float, float]
    yaw: float
    group: int
    room: int


@dataclass
class _Item:
    class_name: str
    x: float
    y: float
    yaw: float
    size: tuple[float, float, float]


def _u(rng: np.random.Generator, lo_hi) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _r2(x: float) -> float:
    return float(round(float(x), 2))


def sample_size(rng: np.random.Generator, class_name: str, max_height: float) -> tuple[float, float, float]:
    """(width, depth, height) in metres on a 1 cm grid (height on 2 cm, so its half is on 1 cm)."""
    wr, dr, hr = CATALOG[class_name][:3]
    h = min(_u(rng, hr), max_height)
    return _r2(_u(rng, wr)), _r2(_u(rng, dr)), float(round(h * 50.0) / 50.0)


def canonical_angle(yaw: float, size: tuple[float, float, float]) -> tuple[float, float]:
    """SpatialLM's box-angle convention: a box is symmetric under a half turn (a quarter turn when its
    footprint is square), so ``angle`` is reduced to [-pi, 0) ([-pi, -pi/2) for square footprints) and
    rounded to 0.01 rad. Returns (angle, yaw) where ``yaw`` = ``angle`` + the multiple of the symmetry
    that keeps the box frame's front where it was (for laying out its parts)."""
    sym = math.pi / 2 if abs(size[0] - size[1]) < 1e-3 else math.pi
    w = wrap_angle(yaw)
    a = (w + math.pi) % sym - math.pi
    a_r = round(a, 2)
    if a_r >= -math.pi + sym - 0.005:
        a_r = round(a_r - sym, 2)
    a_r = max(a_r, round(-math.pi, 2))
    k = round((w - a_r) / sym)
    return float(a_r), float(a_r + k * sym)


# -- part shapes -------------------------------------------------------------------------------
def furniture_parts(
    shape: str, size: tuple[float, float, float], rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parts of a piece of furniture as boxes in its local frame (centred on the box centre).

    Returns centres (P, 3), full extents (P, 3), all inside the box ``[-size/2, size/2]``, and a
    (P,) bool flag marking legs (they may get a second colour).
    """
    lx, ly, lz = size
    hx, hy, hz = lx / 2, ly / 2, lz / 2
    parts: list[tuple[tuple[float, float, float], tuple[float, float, float], bool]] = []

    def add(x0, x1, y0, y1, z0, z1, leg=False):
        parts.append((((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2 - hz), (x1 - x0, y1 - y0, z1 - z0), leg))

    def legs(inset, leg, z_top):
        for sx in (-1, 1):
            for sy in (-1, 1):
                cx, cy = sx * (hx - inset - leg / 2), sy * (hy - inset - leg / 2)
                add(cx - leg / 2, cx + leg / 2, cy - leg / 2, cy + leg / 2, 0.0, z_top, True)

    if shape == "table":
        top = min(0.05, 0.3 * lz)
        add(-hx, hx, -hy, hy, lz - top, lz)
        leg = min(float(rng.uniform(0.04, 0.08)), 0.25 * min(lx, ly))
        legs(float(rng.uniform(0.0, 0.06)) * (min(lx, ly) > 0.5), leg, lz - top)
    elif shape == "chair":
        seat = min(float(rng.uniform(0.42, 0.5)), lz - 0.2)
        back = 0.06
        add(-hx, hx, -hy, hy, seat - 0.05, seat)
        add(-hx, hx, -hy, -hy + back, seat, lz)
        legs(0.0, 0.035, seat - 0.05)
    elif shape == "stool":
        add(-hx, hx, -hy, hy, lz - 0.05, lz)
        legs(0.02, 0.03, lz - 0.05)
    elif shape == "sofa":
        back = float(rng.uniform(0.15, 0.25))
        arm = float(rng.uniform(0.1, 0.2))
        arm_h = min(float(rng.uniform(0.5, 0.65)), lz)
        seat_h = min(float(rng.uniform(0.38, 0.48)), arm_h)
        add(-hx + arm, hx - arm, -hy + back, hy, 0.0, seat_h)
        add(-hx, hx, -hy, -hy + back, 0.0, lz)
        add(-hx, -hx + arm, -hy + back, hy, 0.0, arm_h)
        add(hx - arm, hx, -hy + back, hy, 0.0, arm_h)
    elif shape == "bed" and lz >= 0.7:
        head = float(rng.uniform(0.05, 0.1))
        mattress = float(rng.uniform(0.4, 0.6))
        add(-hx, hx, -hy + head, hy, 0.0, mattress)
        add(-hx, hx, -hy, -hy + head, 0.0, lz)
    else:
        add(-hx, hx, -hy, hy, 0.0, lz)
    centers = np.array([p[0] for p in parts], dtype=float)
    sizes = np.array([p[1] for p in parts], dtype=float)
    is_leg = np.array([p[2] for p in parts], dtype=bool)
    return centers, sizes, is_leg


# -- arrangements ------------------------------------------------------------------------------
def _bed_set(rng, clutter, max_h):
    bw, bl, bh = sample_size(rng, "bed", max_h)
    items = [_Item("bed", 0.0, bl / 2, 0.0, (bw, bl, bh))]
    n = 2 if clutter else int(rng.integers(0, 3))
    if n:
        nw, nd, nh = sample_size(rng, "nightstand", max_h)
        gap = 0.0 if clutter else _r2(rng.uniform(0.03, 0.25))
        sides = (-1, 1) if n == 2 else ((-1,) if rng.random() < 0.5 else (1,))
        for s in sides:
            items.append(_Item("nightstand", s * (bw / 2 + gap + nw / 2), nd / 2, 0.0, (nw, nd, nh)))
    return items, "wall"


def _dining_set(rng, clutter, max_h):
    tw, td, th = sample_size(rng, "dining_table", max_h)
    items = [_Item("dining_table", 0.0, 0.0, 0.0, (tw, td, th))]
    cw, cd, ch = sample_size(rng, "chair", max_h)
    cw = _r2(min(cw, cd + 0.04))
    if clutter:
        k = max(1, min(4, int(tw // cw)))
        xs = (np.arange(k) - (k - 1) / 2) * cw
        gap = 0.0
    else:
        k = int(rng.integers(1, max(2, int(tw // (cw + 0.15)) + 1)))
        xs = (np.arange(k) - (k - 1) / 2) * (tw / k)
        gap = _r2(rng.uniform(0.05, 0.3))
    for side in (-1, 1):
        if not clutter and rng.random() < 0.2:
            continue
        for x in xs:
            items.append(_Item("chair", float(x), side * (td / 2 + gap + cd / 2), 0.0 if side < 0 else math.pi, (cw, cd, ch)))
    if clutter or rng.random() < 0.4:
        for side in (-1, 1):
            items.append(_Item("chair", side * (tw / 2 + gap + cd / 2), 0.0, side * math.pi / 2, (cw, cd, ch)))
    return items, "free"


def _sofa_set(rng, clutter, max_h):
    sw, sd, sh = sample_size(rng, "sofa", max_h)
    items = [_Item("sofa", 0.0, sd / 2, 0.0, (sw, sd, sh))]
    if clutter or rng.random() < 0.5:
        tw, td, th = sample_size(rng, "side_table", max_h)
        gap = 0.0 if clutter else _r2(rng.uniform(0.05, 0.2))
        sides = (-1, 1) if clutter else ((-1,) if rng.random() < 0.5 else (1,))
        for s in sides:
            items.append(_Item("side_table", s * (sw / 2 + gap + tw / 2), td / 2, 0.0, (tw, td, th)))
    if rng.random() < 0.8:
        cw, cd, ch = sample_size(rng, "coffee_table", max_h)
        cw = min(cw, sw)
        items.append(_Item("coffee_table", 0.0, sd + _r2(rng.uniform(0.3, 0.5)) + cd / 2, 0.0, (cw, cd, ch)))
    return items, "wall"


def _row(rng, clutter, max_h, classes, k_range, same_size: bool):
    k = int(rng.integers(k_range[0], k_range[1] + 1))
    items, x = [], 0.0
    size = None
    for _ in range(k):
        cls = classes[int(rng.integers(len(classes)))] if not same_size else classes[0]
        if size is None or not same_size:
            size = sample_size(rng, cls, max_h)
        w, d, h = size
        items.append(_Item(cls, x + w / 2, d / 2, 0.0, (w, d, h)))
        x += w + (0.0 if clutter else _r2(rng.uniform(0.05, 0.4)))
    for it in items:
        it.x -= x / 2
    return items


def _storage_row(rng, clutter, max_h):
    classes = ("cabinet", "cabinet", "wardrobe", "dresser", "refrigerator")
    return _row(rng, clutter, max_h, classes, (2, 4) if clutter else (1, 3), same_size=False), "wall"


def _chair_row(rng, clutter, max_h):
    return _row(rng, clutter, max_h, ("chair",), (3, 6) if clutter else (2, 4), same_size=True), "either"


def _single(classes):
    def make(rng, clutter, max_h):
        cls = classes[int(rng.integers(len(classes)))]
        w, d, h = sample_size(rng, cls, max_h)
        return [_Item(cls, 0.0, d / 2, 0.0, (w, d, h))], "either"

    return make


def _tv_set(rng, clutter, max_h):
    w, d, h = sample_size(rng, "tv_cabinet", max_h)
    return [_Item("tv_cabinet", 0.0, d / 2, 0.0, (w, d, h))], "wall"


_SINGLES = _single(("chair", "stool", "side_table", "cabinet", "nightstand", "dresser", "coffee_table", "sofa"))
ROOM_TYPES: dict[str, tuple[Callable, ...]] = {
    "bedroom": (_bed_set, _storage_row, _SINGLES, _single(("chair", "stool", "dresser"))),
    "living": (_sofa_set, _tv_set, _SINGLES, _chair_row),
    "dining": (_dining_set, _storage_row, _single(("refrigerator", "cabinet")), _SINGLES),
    "storage": (_storage_row, _chair_row, _SINGLES, _storage_row),
}

_ROOM_TYPE_PROBS = np.array([0.3, 0.25, 0.25, 0.2])  # bedroom, living, dining, storage


# -- placement ---------------------------------------------------------------------------------
def _poly(center_xy, size_xy, yaw):
    from shapely.geometry import Polygon

    return Polygon(box_footprint(np.asarray(center_xy), np.asarray(size_xy), yaw))


def door_clearances(plan) -> list:
    """Shapely rectangles kept free of furniture in front of and behind every door."""
    out = []
    for o in plan.openings:
        if o.kind != "door":
            continue
        w = plan.walls[o.wall]
        c = o.center(plan.walls)
        out.append(_poly(c[:2], (o.width + 0.1, w.thickness + 2 * _DOOR_CLEARANCE), w.yaw))
    return out


def _edges(free) -> list[tuple[np.ndarray, np.ndarray]]:
    from shapely.geometry.polygon import orient

    ring = np.asarray(orient(free, sign=1.0).exterior.coords)
    return [(ring[i], ring[i + 1]) for i in range(len(ring) - 1)]


def _materialize(items, origin, yaw, group, room) -> list[BoxGeom]:
    rot = rot2(yaw)
    out = []
    for it in items:
        c = rot @ np.array([it.x, it.y]) + origin
        angle, box_yaw = canonical_angle(yaw + it.yaw, it.size)
        out.append(BoxGeom(it.class_name, (_r2(c[0]), _r2(c[1]), _r2(it.size[2] / 2)), angle, it.size, box_yaw, group, room))
    return out


def place_furniture(plan, rng: np.random.Generator, cfg: SceneConfig) -> list[BoxGeom]:
    """Arrangements per room, placed without overlap inside the free floor, away from doors.

    Boxes may touch (within 6 mm after 1 cm rounding) but never interpenetrate further.
    """
    max_h = plan.height - 0.15
    clear = door_clearances(plan)
    boxes: list[BoxGeom] = []
    shrunk: list = []
    group = 0
    types = tuple(ROOM_TYPES)
    for r, free in enumerate(plan.free):
        free_tol = free.buffer(_CONTAIN_TOL, join_style="mitre")
        edges = [e for e in _edges(free) if np.linalg.norm(e[1] - e[0]) > 0.3]
        room_type = types[int(rng.choice(len(types), p=_ROOM_TYPE_PROBS))]
        makers = list(ROOM_TYPES[room_type])
        n_groups = int(rng.integers(cfg.groups_per_room[0], cfg.groups_per_room[1] + 1))
        while len(makers) < n_groups:
            makers.append(_SINGLES)
        for make in makers[:n_groups]:
            clutter = bool(rng.random() < cfg.clutter_prob)
            for attempt in range(2):  # a packed arrangement that does not fit is retried loose (smaller)
                placed = _place_group(make(rng, clutter and attempt == 0, max_h), free, free_tol, edges, clear,
                                      shrunk, group, r, rng, cfg)
                if placed is not None:
                    break
            if placed is not None:
                boxes.extend(placed[0])
                shrunk.extend(placed[1])
                group += 1
    # SpatialLM's order: by centre (y, then x)
    boxes.sort(key=lambda b: (b.center[1], b.center[0]))
    return boxes


def _place_group(made, free, free_tol, edges, clear, shrunk, group, r, rng, cfg):
    """Try ``cfg.placement_tries`` random poses of one arrangement; (boxes, shrunk polygons) or None."""
    import shapely

    items, anchor = made
    polys_local = [_poly((it.x, it.y), it.size[:2], it.yaw) for it in items]
    x0, y0, x1, y1 = shapely.union_all(polys_local).bounds
    for it in items:  # group frame: x centred, back edge at y = 0
        it.x -= (x0 + x1) / 2
        it.y -= y0
    gw, gd = x1 - x0, y1 - y0
    placed = None
    for _ in range(cfg.placement_tries):
        on_wall = anchor == "wall" or (anchor == "either" and rng.random() < 0.6)
        if on_wall:
            ok = [e for e in edges if np.linalg.norm(e[1] - e[0]) >= gw + 0.02]
            if not ok:
                continue
            lens = np.array([np.linalg.norm(e[1] - e[0]) - gw for e in ok]) + 1e-3
            p, q = ok[int(rng.choice(len(ok), p=lens / lens.sum()))]
            d = (q - p) / np.linalg.norm(q - p)
            n = np.array([-d[1], d[0]])
            t = float(rng.uniform(0.01 + gw / 2, np.linalg.norm(q - p) - 0.01 - gw / 2))
            origin = p + d * t + n * float(rng.uniform(0.01, 0.02))
            yaw = math.atan2(d[1], d[0]) + float(rng.normal(0.0, cfg.yaw_jitter)) * (rng.random() < 0.3)
        else:
            bx0, by0, bx1, by1 = free.bounds
            centre = np.array([rng.uniform(bx0, bx1), rng.uniform(by0, by1)])
            if rng.random() < cfg.free_yaw_prob:
                yaw = float(rng.uniform(-math.pi, math.pi))
            else:
                yaw = float(rng.integers(4)) * math.pi / 2 + float(rng.normal(0.0, cfg.yaw_jitter))
            origin = centre - rot2(yaw) @ np.array([0.0, gd / 2])
        cand = _materialize(items, origin, yaw, group, r)
        polys = [_poly(b.center[:2], b.size[:2], b.yaw) for b in cand]
        if not all(free_tol.contains(pg) for pg in polys):
            continue
        small = [pg.buffer(-_TOUCH_TOL, join_style="mitre") for pg in polys]
        if any(pg.intersects(c) for pg in polys for c in clear):
            continue
        if shrunk and any(bool(np.any(shapely.intersects(np.asarray(shrunk, dtype=object), s))) for s in small):
            continue
        if any(small[i].intersects(small[j]) for i in range(len(small)) for j in range(i + 1, len(small))):
            continue
        placed = (cand, small)
        break
    return placed


def touching_pairs(boxes: list[BoxGeom], tol: float = 0.02) -> int:
    """Number of box pairs whose footprints are within ``tol`` m of each other (contact)."""
    polys = [_poly(b.center[:2], b.size[:2], b.yaw) for b in boxes]
    n = 0
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            if polys[i].distance(polys[j]) <= tol:
                n += 1
    return n
