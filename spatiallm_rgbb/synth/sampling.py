"""Surface sampling of a floor plan and its furniture into a labelled, coloured point cloud.

Every visible surface is a planar rectangle (or a floor polygon) sampled uniformly at
``points_per_m2`` x a scene factor (low-support scenes) x a per-surface jitter. Hidden parts are
removed by geometry: faces inside another wall (corners, junctions), wall faces inside a door/window
hole, anything pressed against furniture or walls. Then holes and occlusion-like blobs are cut, xyz
noise is added, and the order is shuffled.

Colours do not depend on the class: every surface (wall face, floor, ceiling, door leaf, window
pane, box) draws its base colour from one distribution, plus per-point noise. Reveals (the sides of a
hole) take the colour of their wall's face, as painted reveals do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..codes import FURNITURE, OPENING, OTHER, WALL
from .config import SceneConfig
from .floorplan import FloorPlan
from .furniture import CATALOG, BoxGeom, furniture_parts
from .geometry import blob_mask, inside_boxes_mask, sample_polygon, sample_rectangles

# face tags
_WALL_FACE, _WALL_TOP, _OPENING, _FURN, _FLOOR, _CEIL = range(6)
_OCCLUSION_PAD = 0.02  # m: surfaces this close to a furniture part are hidden by it
_FURN_TOUCH_PAD = 0.01  # m: furniture faces this close to another part are hidden
_FURN_WALL_PAD = 0.025  # m: furniture faces this close to a wall are hidden


@dataclass
class SampledCloud:
    """Points (N, 3) float32 m, colours (N, 3) uint8, groups (N,) int64, instances (N,) int64."""

    points: np.ndarray
    colors: np.ndarray
    groups: np.ndarray
    instances: np.ndarray
    density_factor: float


class _Faces:
    """Accumulates rectangles with their labels, surface (colour) ids and rejection owners."""

    def __init__(self, rng: np.random.Generator, cfg: SceneConfig, base_density: float):
        self.rng, self.cfg, self.base = rng, cfg, base_density
        self.o, self.u, self.v, self.dens = [], [], [], []
        self.group, self.inst, self.surf, self.tag, self.owner = [], [], [], [], []
        self.surface_jitter: list[float] = []

    def new_surface(self) -> int:
        self.surface_jitter.append(float(self.rng.lognormal(0.0, self.cfg.surface_density_jitter)))
        return len(self.surface_jitter) - 1

    def add(self, origin, u, v, *, group, inst, surf, tag, owner=-1, factor=1.0):
        self.o.append(origin)
        self.u.append(u)
        self.v.append(v)
        self.dens.append(self.base * self.surface_jitter[surf] * factor)
        self.group.append(group)
        self.inst.append(inst)
        self.surf.append(surf)
        self.tag.append(tag)
        self.owner.append(owner)

    def sample(self):
        pts, face = sample_rectangles(np.array(self.o), np.array(self.u), np.array(self.v), np.array(self.dens), self.rng)
        arr = {k: np.asarray(getattr(self, k), dtype=np.int64)[face] for k in ("group", "inst", "surf", "tag", "owner")}
        return pts, arr


def _v3(xy, z=0.0) -> np.ndarray:
    return np.array([xy[0], xy[1], z], dtype=float)


def _box_faces(center, half, yaw, skip_bottom: bool):
    """The 6 (or 5) faces of a z-rotated box as (origin, u, v) triples."""
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    hx, hy, hz = half
    faces = []
    for sign in (1.0, -1.0):
        faces.append((center + sign * hx * ex - hy * ey - hz * ez, 2 * hy * ey, 2 * hz * ez))
        faces.append((center + sign * hy * ey - hx * ex - hz * ez, 2 * hx * ex, 2 * hz * ez))
    faces.append((center + hz * ez - hx * ex - hy * ey, 2 * hx * ex, 2 * hy * ey))
    if not skip_bottom:
        faces.append((center - hz * ez - hx * ex - hy * ey, 2 * hx * ex, 2 * hy * ey))
    return faces


def _random_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) base colours (0-255 floats) from one distribution: half greyish, half any colour."""
    grey = rng.random(n) < 0.5
    level = rng.uniform(40.0, 230.0, size=n)
    greys = level[:, None] + rng.normal(0.0, 8.0, size=(n, 3))
    anys = rng.uniform(20.0, 235.0, size=(n, 3))
    return np.where(grey[:, None], greys, anys)


@dataclass
class _Solids:
    """Axis boxes (centres, half sizes, yaws) that hide surfaces: door/window holes and furniture parts."""

    centers: list
    halves: list
    yaws: list
    owners: list


def sample_scene(plan: FloorPlan, boxes: list[BoxGeom], rng: np.random.Generator, cfg: SceneConfig) -> SampledCloud:
    """Sample the plan's walls, openings, floors (and ceiling) and the boxes' parts.

    Instance ids: wall i -> i; opening j (doors then windows, as ``plan.openings``) -> n_walls + j;
    box k -> n_walls + n_openings + k. Points of floors/ceilings get -1.

    One pass over the surfaces in a fixed order of random draws (the steps below draw in exactly this order; a
    change of order would change every seeded scene and every dataset written so far).
    """
    low = rng.random() < cfg.low_support_prob
    factor = float(rng.uniform(*cfg.low_support_factor)) if low else 1.0
    ceiling = bool(rng.random() < cfg.ceiling_prob)
    F = _Faces(rng, cfg, cfg.points_per_m2 * factor)
    face_surface = _add_walls(F, plan, ceiling)
    rooms_floor_sid = [F.new_surface() for _ in plan.rooms]
    holes = _add_openings(F, plan, cfg, face_surface, rooms_floor_sid)
    parts = _add_furniture(F, boxes, rng, len(plan.walls) + len(plan.openings))
    pts, a = F.sample()
    pts, a = _add_floors(F, plan, ceiling, rooms_floor_sid, pts, a, rng, cfg)
    keep = ~_hidden(pts, a["tag"], a["owner"], plan, holes, parts)
    sel = _dropouts(pts, keep, plan, rng, cfg)
    pts = pts[sel] + rng.normal(0.0, cfg.noise_std, size=(len(sel), 3))
    base_colours = _random_colours(rng, len(F.surface_jitter))
    col = base_colours[a["surf"][sel]] + rng.normal(0.0, cfg.colour_noise_std, size=(len(sel), 3))
    colors = np.clip(np.rint(col), 0, 255).astype(np.uint8)
    return SampledCloud(pts.astype(np.float32), colors, a["group"][sel].astype(np.int64),
                        a["inst"][sel].astype(np.int64), factor)


def _add_walls(F: _Faces, plan: FloorPlan, ceiling: bool) -> dict[tuple[int, int], int]:
    """Every wall's visible faces (inner faces of exterior walls extended only round reflex corners) and, without
    a ceiling, its top; returns the surface id of each ``(wall, side)`` face."""
    from shapely.geometry import Point

    def footprint_contains(xy) -> bool:
        return bool(plan.footprint.contains(Point(float(xy[0]), float(xy[1]))))

    H = plan.height
    face_surface: dict[tuple[int, int], int] = {}
    for i, w in enumerate(plan.walls):
        d, n = _v3(w.direction), _v3(w.normal)
        start = _v3(w.a) - d * w.ext
        span = d * (w.length + 2 * w.ext)
        for side in (1, -1):
            if w.exterior and side != w.inward and not plan.outer_faces:
                continue
            sid = F.new_surface()
            face_surface[(i, side)] = sid
            u0, u1 = -w.ext, w.length + w.ext
            if w.exterior and side == w.inward:  # inner face: extended only round reflex corners
                off = w.normal * side * w.thickness / 2
                if not footprint_contains(np.asarray(w.a) - w.direction * 0.01 + off):
                    u0 = 0.0
                if not footprint_contains(np.asarray(w.b) + w.direction * 0.01 + off):
                    u1 = w.length
            F.add(_v3(w.a) + d * u0 + n * side * w.thickness / 2, d * (u1 - u0), np.array([0.0, 0.0, H]),
                  group=WALL, inst=i, surf=sid, tag=_WALL_FACE, owner=i)
        if not ceiling:
            sid = F.new_surface()
            F.add(start - n * w.thickness / 2 + np.array([0.0, 0.0, H]), span, n * w.thickness,
                  group=WALL, inst=i, surf=sid, tag=_WALL_TOP, owner=i)
    return face_surface


def _add_openings(F: _Faces, plan: FloorPlan, cfg: SceneConfig, face_surface: dict, rooms_floor_sid: list) -> _Solids:
    """Reveals, door leaves, window panes and floor thresholds under doors (or, with ``invisible_openings``, faces
    flush with the wall that differ only in label); returns the holes they cut into their walls."""
    walls = plan.walls
    holes = _Solids([], [], [], [])
    for j, o in enumerate(plan.openings):
        w = walls[o.wall]
        d, n = _v3(w.direction), _v3(w.normal)
        inst = len(walls) + j
        t2 = w.thickness / 2
        inner_side = w.inward if w.exterior else 1
        reveal_sid = face_surface.get((o.wall, inner_side), face_surface.get((o.wall, -inner_side)))
        n_lo, n_hi = -t2, t2
        if o.leaf_offset is not None and len(o.leaf_sides) == 1:  # seen from one side: up to the leaf/pane
            n_lo, n_hi = sorted((o.leaf_offset, o.leaf_sides[0] * t2))
        u0 = o.s - o.width / 2
        base = _v3(w.a) + d * u0 + np.array([0.0, 0.0, o.bottom])
        depth = n * (n_hi - n_lo)
        up = np.array([0.0, 0.0, o.height])
        if cfg.invisible_openings:  # flush with every sampled face, its surface (colour, density): only labels differ
            for side in (1, -1):
                if (o.wall, side) in face_surface:
                    F.add(base + n * side * t2, d * o.width, up, group=OPENING, inst=inst, surf=face_surface[(o.wall, side)],
                          tag=_OPENING)
        else:
            for du in (0.0, o.width):  # jambs
                F.add(base + d * du + n * n_lo, depth, up, group=OPENING, inst=inst, surf=reveal_sid, tag=_OPENING)
            F.add(base + up + n * n_lo, d * o.width, depth, group=OPENING, inst=inst, surf=reveal_sid, tag=_OPENING)
            if o.kind == "window":
                F.add(base + n * n_lo, d * o.width, depth, group=OPENING, inst=inst, surf=reveal_sid, tag=_OPENING)
            if o.leaf_offset is not None:
                sid = F.new_surface()
                pane = cfg.window_pane_density if o.kind == "window" else 1.0
                F.add(base + n * o.leaf_offset, d * o.width, up, group=OPENING, inst=inst, surf=sid, tag=_OPENING,
                      factor=pane)
            if o.kind == "door":
                room = _room_beside(plan, o)
                F.add(base + n * n_lo, d * o.width, depth, group=OTHER, inst=-1, surf=rooms_floor_sid[room], tag=_FLOOR)
        holes.centers.append(o.center(walls))
        holes.halves.append([o.width / 2, t2 + 0.02, o.height / 2])
        holes.yaws.append(w.yaw)
    return holes


def _add_furniture(F: _Faces, boxes: list[BoxGeom], rng: np.random.Generator, first_inst: int) -> _Solids:
    """Every box's parts (legs may take their own colour), all faces but those resting on the floor; returns the
    parts as solids (each its own owner)."""
    parts = _Solids([], [], [], [])
    for k, b in enumerate(boxes):
        inst = first_inst + k
        main_sid = F.new_surface()
        leg_sid = F.new_surface() if rng.random() < 0.5 else main_sid
        centers, sizes, is_leg = furniture_parts(CATALOG[b.class_name][3], b.size, rng)
        cy, sy = np.cos(b.yaw), np.sin(b.yaw)
        for pc, ps, leg in zip(centers, sizes, is_leg):
            wc = np.array([b.center[0] + cy * pc[0] - sy * pc[1], b.center[1] + sy * pc[0] + cy * pc[1], b.center[2] + pc[2]])
            half = ps / 2
            pid = len(parts.centers)
            parts.centers.append(wc)
            parts.halves.append(half)
            parts.yaws.append(b.yaw)
            parts.owners.append(pid)
            for origin, u, v in _box_faces(wc, half, b.yaw, skip_bottom=wc[2] - half[2] < 0.005):
                F.add(origin, u, v, group=FURNITURE, inst=inst, surf=leg_sid if leg else main_sid, tag=_FURN, owner=pid)
    return parts


def _add_floors(F: _Faces, plan: FloorPlan, ceiling: bool, rooms_floor_sid: list, pts: np.ndarray, a: dict,
                rng: np.random.Generator, cfg: SceneConfig) -> tuple:
    """The sampled faces plus every room's free floor (and ceiling) and the optional outside ground strip:
    ``(points, {surf, tag, group, inst, owner})``."""
    keys = ("surf", "tag", "group", "inst", "owner")
    chunks = [pts]
    cols = {k: [a[k]] for k in keys}

    def append(p: np.ndarray, surf: int, tag: int) -> None:
        chunks.append(p)
        for k, val in zip(keys, (surf, tag, OTHER, -1, -1)):
            cols[k].append(np.full(len(p), val, dtype=np.int64))

    for r, free in enumerate(plan.free):
        layers = [(0.0, rooms_floor_sid[r], _FLOOR)]
        if ceiling:
            layers.append((plan.height, F.new_surface(), _CEIL))
        for z, sid, tag in layers:
            append(sample_polygon(free, z, F.base * F.surface_jitter[sid], rng), sid, tag)
    if cfg.room_offset[1] > 0:  # sparse outside ground on the low x / y sides: the room is not at the shift origin
        ground_sid = F.new_surface()
        append(_outside_ground(np.concatenate(chunks), rng, cfg, F.base * F.surface_jitter[ground_sid]), ground_sid,
               _FLOOR)
    return np.concatenate(chunks), {k: np.concatenate(v) for k, v in cols.items()}


def _hidden(pts: np.ndarray, tag: np.ndarray, owner: np.ndarray, plan: FloorPlan, holes: _Solids,
            parts: _Solids) -> np.ndarray:
    """(N,) bool: points on surfaces hidden by geometry (a wall face inside another wall or a hole, a wall top
    under an earlier wall, anything pressed against furniture, furniture faces touching another part or a wall)."""
    walls = plan.walls
    drop = np.zeros(len(pts), dtype=bool)
    wc = np.array([w.solid()[0] for w in walls])
    wh = np.array([w.solid()[1] for w in walls])
    wy = np.array([w.solid()[2] for w in walls])
    idx = np.flatnonzero(tag == _WALL_FACE)
    drop[idx] |= inside_boxes_mask(pts[idx], wc, wh, wy, pad=-0.001, point_owner=owner[idx],
                                   box_owner=np.arange(len(walls)))
    if holes.centers:
        drop[idx] |= inside_boxes_mask(pts[idx], np.array(holes.centers), np.array(holes.halves), np.array(holes.yaws))
    tops = np.flatnonzero(tag == _WALL_TOP)
    wh_tall = wh + np.array([0.0, 0.0, 0.01])
    for i in range(1, len(walls)):
        ti = tops[owner[tops] == i]
        drop[ti] |= inside_boxes_mask(pts[ti], wc[:i], wh_tall[:i], wy[:i], pad=-0.001)
    if parts.centers:
        pc_, ph_, py_ = np.array(parts.centers), np.array(parts.halves), np.array(parts.yaws)
        non_furn = np.flatnonzero(tag != _FURN)
        drop[non_furn] |= inside_boxes_mask(pts[non_furn], pc_, ph_, py_, pad=_OCCLUSION_PAD)
        furn = np.flatnonzero(tag == _FURN)
        drop[furn] |= inside_boxes_mask(pts[furn], pc_, ph_, py_, pad=_FURN_TOUCH_PAD,
                                        point_owner=owner[furn], box_owner=np.array(parts.owners))
        drop[furn] |= inside_boxes_mask(pts[furn], wc, wh, wy, pad=_FURN_WALL_PAD)
    return drop


def _dropouts(pts: np.ndarray, keep: np.ndarray, plan: FloorPlan, rng: np.random.Generator,
              cfg: SceneConfig) -> np.ndarray:
    """Indices of the kept points after small holes and occlusion-like blobs, the ``max_points`` cap and a
    shuffle."""
    area = sum(f.area for f in plan.free)
    n_small = int(round(rng.uniform(cfg.small_holes[0], cfg.small_holes[1]) * area / 10.0))
    n_big = int(rng.integers(int(cfg.occluders[0]), int(cfg.occluders[1]) + 1))
    cand = np.flatnonzero(keep)
    if len(cand) and n_small + n_big:
        centres = pts[cand[rng.integers(len(cand), size=n_small + n_big)]]
        radii = np.concatenate([rng.uniform(*cfg.small_hole_radius, size=n_small), rng.uniform(*cfg.occluder_radius, size=n_big)])
        in_small = blob_mask(pts, centres[:n_small], radii[:n_small])
        in_big = blob_mask(pts, centres[n_small:], radii[n_small:])
        keep = keep & ~in_small
        keep &= ~(in_big & (rng.random(len(pts)) >= cfg.occluder_keep))
    sel = np.flatnonzero(keep)
    if cfg.max_points is not None and len(sel) > cfg.max_points:
        sel = np.sort(rng.choice(sel, size=int(cfg.max_points), replace=False))
    return sel[rng.permutation(len(sel))]


def _outside_ground(pts: np.ndarray, rng: np.random.Generator, cfg: SceneConfig, density: float) -> np.ndarray:
    """Points (M, 3) of an L-shaped ground strip at z = 0 outside the scene's bounding box on its low x and low y
    sides, each ``cfg.room_offset`` metres wide (drawn per side), at ``cfg.outside_ground_density`` x ``density``."""
    from shapely.geometry import box
    from shapely.ops import unary_union

    x0, y0 = pts[:, 0].min() - 0.02, pts[:, 1].min() - 0.02
    x1, y1 = pts[:, 0].max(), pts[:, 1].max()
    dx, dy = (float(rng.uniform(*cfg.room_offset)) for _ in range(2))
    parts = [box(x0 - dx, y0 - dy, x1, y0), box(x0 - dx, y0 - dy, x0, y1)]
    strip = unary_union([p for p in parts if p.area > 1e-6])
    if strip.is_empty:
        return np.zeros((0, 3))
    return sample_polygon(strip, 0.0, density * cfg.outside_ground_density, rng)


def _room_beside(plan: FloorPlan, o) -> int:
    """Index of a room next to opening ``o`` (for the colour of the floor threshold under a door)."""
    from shapely.geometry import Point

    w = plan.walls[o.wall]
    c = o.center(plan.walls)[:2]
    for side in (w.inward if w.exterior else 1, -1, 1):
        p = Point(*(c + w.normal * side * (w.thickness / 2 + 0.05)))
        for r, room in enumerate(plan.rooms):
            if room.contains(p):
                return r
    return 0
