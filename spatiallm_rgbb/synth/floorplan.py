"""Floor plans: a rectangular or L-shaped footprint split into 1-3 rooms, walls, doors and windows.

All values are metres on a 1 cm grid (rounded before any point is sampled), so the layout text
describes the sampled geometry exactly. Walls are centre lines with a thickness; exterior walls are
the footprint's edges, interior walls split the footprint and end on other walls' centre lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .config import SceneConfig

_JUNCTION_MARGIN = 0.1  # m kept free of openings beside a wall junction
_OPENING_GAP = 0.3  # m between two openings on one wall
_EPS = 1e-6


def _r2(x: float) -> float:
    """Round to the 1 cm grid (a plain Python float)."""
    return float(round(float(x), 2))


def _r_even(x: float) -> float:
    """Round to an even number of centimetres (so that half of it is on the 1 cm grid)."""
    return float(round(float(x) * 50.0) / 50.0)


def _uniform(rng: np.random.Generator, lo_hi) -> float:
    return float(rng.uniform(float(lo_hi[0]), float(lo_hi[1])))


@dataclass
class WallGeom:
    """A wall: centre line a -> b (xy, m), thickness and height (m).

    ``inward`` is +1 / -1 when the left normal of a -> b points into / out of the footprint
    (exterior walls) and 0 for interior walls. ``ext`` is how far the wall's solid extends past each
    end along its axis (exterior walls: half their thickness, so corners are closed).
    """

    a: tuple[float, float]
    b: tuple[float, float]
    thickness: float
    height: float
    exterior: bool
    inward: int
    ext: float

    @property
    def length(self) -> float:
        return math.hypot(self.b[0] - self.a[0], self.b[1] - self.a[1])

    @property
    def direction(self) -> np.ndarray:
        """(2,) unit vector a -> b."""
        d = np.array([self.b[0] - self.a[0], self.b[1] - self.a[1]], dtype=float)
        return d / np.linalg.norm(d)

    @property
    def normal(self) -> np.ndarray:
        """(2,) unit left normal of a -> b."""
        d = self.direction
        return np.array([-d[1], d[0]])

    @property
    def yaw(self) -> float:
        return math.atan2(self.b[1] - self.a[1], self.b[0] - self.a[0])

    def to_local(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) xy -> (u along a -> b from a, n along the left normal), metres."""
        d = np.asarray(xy, dtype=float) - np.asarray(self.a)
        return d @ self.direction, d @ self.normal

    def solid(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The wall's solid as a z-rotated box: centre (3,), half extents (3,), yaw."""
        mid = 0.5 * (np.asarray(self.a) + np.asarray(self.b))
        center = np.array([mid[0], mid[1], 0.5 * self.height])
        half = np.array([0.5 * self.length + self.ext, 0.5 * self.thickness, 0.5 * self.height])
        return center, half, self.yaw

    def solid_polygon(self):
        """The solid's xy footprint as a shapely polygon."""
        from shapely.geometry import Polygon

        from .geometry import box_footprint

        c, h, yaw = self.solid()
        return Polygon(box_footprint(c[:2], 2 * h[:2], yaw))


@dataclass
class OpeningGeom:
    """A door or window in wall ``wall``: centre at ``s`` m along a -> b, ``width`` along the wall,
    from ``bottom`` up ``height`` (m). ``leaf_offset``: signed offset (m, along the wall's left normal)
    of the door leaf / window pane from the centre line; ``None`` for an empty doorway.
    ``leaf_sides``: the sides (+1/-1 of the left normal) from which the opening is seen."""

    kind: str
    wall: int
    s: float
    width: float
    bottom: float
    height: float
    leaf_offset: Optional[float]
    leaf_sides: tuple[int, ...] = (1, -1)

    def center(self, walls: list[WallGeom]) -> np.ndarray:
        """(3,) centre of the opening rectangle on the wall's centre line (m)."""
        w = walls[self.wall]
        xy = np.asarray(w.a) + w.direction * self.s
        return np.array([_r2(xy[0]), _r2(xy[1]), _r2(self.bottom + 0.5 * self.height)])


@dataclass
class FloorPlan:
    """Footprint, rooms (shapely polygons on wall centre lines), free floor per room (room minus
    wall solids), walls (canonical order) and openings."""

    footprint: object
    rooms: list
    free: list
    walls: list[WallGeom]
    openings: list[OpeningGeom] = field(default_factory=list)
    l_shaped: bool = False
    height: float = 2.8
    outer_faces: bool = False


# -- footprint ---------------------------------------------------------------------------------
def _footprint_vertices(x0, y0, w, d, notch: Optional[tuple[int, float, float]]) -> list[tuple[float, float]]:
    """CCW vertices of the rectangle [x0, x0+w] x [y0, y0+d], minus a notch (corner k, nw, nd)."""
    x1, y1 = x0 + w, y0 + d
    rect = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    if notch is None:
        return [(_r2(x), _r2(y)) for x, y in rect]
    k, nw, nd = notch
    out = []
    for i, p in enumerate(rect):
        if i != k:
            out.append(p)
            continue
        prev_p, next_p = rect[i - 1], rect[(i + 1) % 4]

        def step(towards, p=p):
            dx, dy = np.sign(towards[0] - p[0]), np.sign(towards[1] - p[1])
            return (p[0] + dx * nw, p[1]) if dx != 0 else (p[0], p[1] + dy * nd)

        q_in = step(prev_p)
        q_out = step(next_p)
        inner = (q_in[0] + q_out[0] - p[0], q_in[1] + q_out[1] - p[1])
        out.extend([q_in, inner, q_out])
    return [(_r2(x), _r2(y)) for x, y in out]


def _split(poly, axis: int, rng: np.random.Generator, min_width: float, prefer: Optional[float]):
    """Split ``poly`` by a line ``x = c`` (axis 0) or ``y = c`` (axis 1).

    Returns (piece_a, piece_b, segments) or None; segments are the new wall centre lines
    ((x, y), (x, y)) inside ``poly`` (parts on its boundary removed).
    """
    from shapely.geometry import LineString
    from shapely.ops import split

    x0, y0, x1, y1 = poly.bounds
    lo, hi = (x0, x1) if axis == 0 else (y0, y1)
    if hi - lo < 2 * min_width:
        return None
    for attempt in range(8):
        if prefer is not None and attempt == 0 and lo + min_width <= prefer <= hi - min_width:
            c = prefer
        else:
            c = round(float(rng.uniform(lo + min_width, hi - min_width)) * 20.0) / 20.0
        c = _r2(c)
        line = (LineString([(c, y0 - 1), (c, y1 + 1)]) if axis == 0 else LineString([(x0 - 1, c), (x1 + 1, c)]))
        pieces = [g for g in split(poly, line).geoms if g.area > 1e-6]
        if len(pieces) != 2:
            continue
        if any(p.buffer(-0.5 * min_width + 0.01).is_empty for p in pieces):
            continue
        inner = line.intersection(poly).difference(poly.exterior.buffer(1e-7))
        parts = list(getattr(inner, "geoms", [inner]))
        segs = []
        for part in parts:
            if part.is_empty or part.length < 0.3:
                continue
            coords = list(part.coords)
            segs.append(((_r2(coords[0][0]), _r2(coords[0][1])), (_r2(coords[-1][0]), _r2(coords[-1][1]))))
        if not segs:
            continue
        pieces.sort(key=lambda p: (p.centroid.y, p.centroid.x))
        return pieces[0], pieces[1], segs
    return None


def _canonical(a, b):
    """SpatialLM's corner order: ``a`` is the corner that sorts first by (z, y, x)."""
    return (a, b) if (a[1], a[0]) <= (b[1], b[0]) else (b, a)


def _make_walls(footprint, interior_segments, t_ext, t_int, height) -> list[WallGeom]:
    from shapely.geometry.polygon import orient

    ring = list(orient(footprint, sign=1.0).exterior.coords)[:-1]
    walls = []
    for i in range(len(ring)):
        p, q = ring[i], ring[(i + 1) % len(ring)]
        a, b = _canonical(p, q)
        inward = 1 if a == p else -1  # CCW ring: the left normal of p -> q points inside
        walls.append(WallGeom(a, b, t_ext, height, True, inward, 0.5 * t_ext))
    for p, q in interior_segments:
        a, b = _canonical(p, q)
        walls.append(WallGeom(a, b, t_int, height, False, 0, 0.0))
    walls.sort(key=lambda w: (w.a[1], w.a[0], w.b[1], w.b[0]))
    return walls


# -- openings ----------------------------------------------------------------------------------
def _blocked_intervals(walls: list[WallGeom], i: int) -> list[tuple[float, float]]:
    w = walls[i]
    t_max = max(x.thickness for x in walls)
    end = 0.5 * t_max + _JUNCTION_MARGIN
    blocked = [(-1.0, end), (w.length - end, w.length + 1.0)]
    for j, other in enumerate(walls):
        if j == i:
            continue
        for p in (other.a, other.b):
            u, n = w.to_local(np.array([p]))
            if abs(n[0]) < _EPS and -_EPS <= u[0] <= w.length + _EPS:
                r = 0.5 * other.thickness + _JUNCTION_MARGIN
                blocked.append((u[0] - r, u[0] + r))
    return blocked


def _free_intervals(length: float, blocked: list[tuple[float, float]]) -> list[tuple[float, float]]:
    cuts = sorted(blocked)
    free, cur = [], 0.0
    for lo, hi in cuts:
        if lo > cur:
            free.append((cur, min(lo, length)))
        cur = max(cur, hi)
    if cur < length:
        free.append((cur, length))
    return [(a, b) for a, b in free if b > a]


def _try_place(rng, plan: FloorPlan, blocked: dict, i: int, width: float) -> Optional[float]:
    """A centre ``s`` (1 cm grid) for an opening of ``width`` on wall ``i``, or None."""
    w = plan.walls[i]
    free = [(a, b) for a, b in _free_intervals(w.length, blocked[i]) if b - a >= width + 0.02]
    if not free:
        return None
    slack = np.array([b - a - width - 0.02 for a, b in free]) + 1e-3
    k = int(rng.choice(len(free), p=slack / slack.sum()))
    a, b = free[k]
    s = _r2(rng.uniform(a + 0.5 * width + 0.01, b - 0.5 * width - 0.01))
    blocked[i].append((s - 0.5 * width - _OPENING_GAP, s + 0.5 * width + _OPENING_GAP))
    return s


def _leaf_sides(w: WallGeom, outer_faces: bool) -> tuple[int, ...]:
    if w.exterior and not outer_faces:
        return (w.inward,)
    return (1, -1)


def _add_door(rng, cfg: SceneConfig, plan: FloorPlan, blocked, i: int) -> bool:
    w = plan.walls[i]
    width = _r2(_uniform(rng, cfg.door_width))
    s = _try_place(rng, plan, blocked, i, width)
    if s is None:
        return False
    height = _r_even(_uniform(rng, cfg.door_height))
    leaf = None
    if rng.random() < cfg.door_leaf_prob:
        side = w.inward if w.exterior else (1 if rng.random() < 0.5 else -1)
        recess = min(_uniform(rng, cfg.door_recess), 0.5 * w.thickness - 0.01)
        leaf = _r2(side * (0.5 * w.thickness - max(recess, 0.01)))
    plan.openings.append(OpeningGeom("door", i, s, width, 0.0, height, leaf, _leaf_sides(w, plan.outer_faces)))
    return True


def _add_window(rng, cfg: SceneConfig, plan: FloorPlan, blocked, i: int) -> bool:
    w = plan.walls[i]
    width = _r2(_uniform(rng, cfg.window_width))
    bottom = _r2(_uniform(rng, cfg.window_sill))
    height = _r_even(min(_uniform(rng, cfg.window_height), w.height - 0.15 - bottom))
    if height < 0.3:
        return False
    s = _try_place(rng, plan, blocked, i, width)
    if s is None:
        return False
    half = 0.5 * w.thickness - 0.01
    pane = _r2(rng.uniform(-half, half))
    plan.openings.append(OpeningGeom("window", i, s, width, bottom, height, pane, _leaf_sides(w, plan.outer_faces)))
    return True


def _place_openings(rng, cfg: SceneConfig, plan: FloorPlan) -> None:
    walls = plan.walls
    blocked = {i: _blocked_intervals(walls, i) for i in range(len(walls))}
    exterior = [i for i, w in enumerate(walls) if w.exterior]
    interior = [i for i, w in enumerate(walls) if not w.exterior]
    for i in interior:
        if rng.random() < cfg.interior_door_prob:
            _add_door(rng, cfg, plan, blocked, i)
    lengths = np.array([walls[i].length for i in exterior])
    probs = lengths / lengths.sum()
    if rng.random() < cfg.entrance_door_prob:
        for _ in range(4):
            if _add_door(rng, cfg, plan, blocked, exterior[int(rng.choice(len(exterior), p=probs))]):
                break
    lo, hi = int(cfg.windows_per_room[0]), int(cfg.windows_per_room[1])
    n_windows = int(sum(rng.integers(lo, hi + 1) for _ in plan.rooms))
    for _ in range(n_windows):
        for _ in range(3):
            if _add_window(rng, cfg, plan, blocked, exterior[int(rng.choice(len(exterior), p=probs))]):
                break
    if not plan.openings:  # every scene gets at least one opening where a wall has room for it
        for i in sorted(exterior, key=lambda k: -walls[k].length):
            if _add_door(rng, cfg, plan, blocked, i):
                break
    # SpatialLM's order: doors, then windows, each sorted by centre (y, then x)
    def key(o: OpeningGeom):
        c = o.center(walls)
        return (o.kind != "door", c[1], c[0])

    plan.openings.sort(key=key)


# -- entry point -------------------------------------------------------------------------------
def make_floorplan(rng: np.random.Generator, cfg: SceneConfig) -> FloorPlan:
    """A random floor plan (footprint, rooms, walls, openings) drawn from ``rng``."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    n_rooms = int(rng.choice(3, p=np.asarray(cfg.multi_room_probs, dtype=float))) + 1
    axis = int(rng.integers(2))
    size = [_uniform(rng, cfg.footprint_size), _uniform(rng, cfg.footprint_size)]
    size[axis] = min(size[axis] * (1.0 + cfg.room_scale_per_extra_room * (n_rooms - 1)),
                     max(cfg.max_footprint_side, size[axis]))
    w, d = (round(s * 20.0) / 20.0 for s in size)
    notch = None
    if rng.random() < cfg.l_shape_prob:
        k = int(rng.integers(4))
        nw = round(w * float(rng.uniform(0.3, 0.55)) * 20.0) / 20.0
        nd = round(d * float(rng.uniform(0.3, 0.55)) * 20.0) / 20.0
        arm = max(cfg.min_room_width, 1.5)
        if nw >= 0.8 and nd >= 0.8 and w - nw >= arm and d - nd >= arm:
            notch = (k, nw, nd)
    x0, y0 = _r2(rng.uniform(0.5, 1.5)), _r2(rng.uniform(0.5, 1.5))
    footprint = Polygon(_footprint_vertices(x0, y0, w, d, notch))
    height = _r2(_uniform(rng, cfg.wall_height))
    t_ext = _r2(_uniform(rng, cfg.exterior_thickness))
    t_int = _r2(_uniform(rng, cfg.interior_thickness))

    rooms, segments = [footprint], []
    prefer = None
    if notch is not None:
        k, nw, _nd = notch
        xs = (x0 + nw, x0 + w - nw)
        ys = (y0 + _nd, y0 + d - _nd)
        # the notch's inner corner lies at these coordinates for corners 0..3 (CCW from bottom-left)
        prefer = _r2([xs[0], xs[1], xs[1], xs[0]][k] if axis == 0 else [ys[0], ys[0], ys[1], ys[1]][k])
    if n_rooms >= 2:
        got = _split(footprint, axis, rng, cfg.min_room_width, prefer if rng.random() < 0.5 else None)
        if got is not None:
            rooms = [got[0], got[1]]
            segments += got[2]
    if n_rooms >= 3 and len(rooms) == 2:
        big = int(np.argmax([r.area for r in rooms]))
        axis2 = 1 - axis if rng.random() < 0.7 else axis
        got = _split(rooms[big], axis2, rng, cfg.min_room_width, None)
        if got is not None:
            rooms = [rooms[1 - big], got[0], got[1]]
            segments += got[2]

    walls = _make_walls(footprint, segments, t_ext, t_int, height)
    solids = unary_union([wl.solid_polygon() for wl in walls])
    free = []
    for room in rooms:
        f = room.difference(solids)
        if f.geom_type != "Polygon":
            f = max(f.geoms, key=lambda g: g.area)
        free.append(f)
    plan = FloorPlan(footprint, rooms, free, walls, [], notch is not None, height,
                     outer_faces=bool(rng.random() < cfg.outer_face_prob))
    _place_openings(rng, cfg, plan)
    return plan
