"""Geometric agreement of per-point labels with a layout (the generator's sanity check).

Works on any :class:`spatiallm_rgbb.layout.Layout` (e.g. one parsed back from the written text), with
instance ids numbered as :func:`spatiallm_rgbb.synth.scene.instance_table` does.
"""

from __future__ import annotations

import numpy as np

from ..codes import FURNITURE, OPENING, OTHER, WALL
from ..layout import Layout


def _wall_frame(w):
    a = np.array([w.ax, w.ay], dtype=float)
    d = np.array([w.bx - w.ax, w.by - w.ay], dtype=float)
    length = float(np.linalg.norm(d))
    d = d / length
    return a, d, np.array([-d[1], d[0]]), length


def _local(points_xy, a, d, n):
    rel = points_xy - a
    return rel @ d, rel @ n


def label_violations(points: np.ndarray, groups: np.ndarray, instances: np.ndarray, layout: Layout,
                     tol: float = 0.04) -> dict[str, int]:
    """Count points whose labels disagree with ``layout`` geometry (``tol`` metres of slack).

    Checks (each a count of offending points; all zero for a consistent scene):
        ``group_instance``: instance kind does not match the group (walls -> wall, doors/windows ->
            opening, boxes -> furniture, -1 -> other) or the instance id is out of range;
        ``furniture_outside_box``: a furniture point outside its (z-rotated) box;
        ``opening_outside_rect``: an opening point outside its door/window rectangle (along the wall,
            in height) or farther than half the wall thickness from the wall's centre plane;
        ``wall_outside_wall``: a wall point outside its wall's slab (length + thickness, height);
        ``wall_in_hole``: a wall point inside one of its wall's door/window holes;
        ``other_in_box`` / ``other_in_opening``: an "other" point strictly inside a box or a hole.

    Args:
        points: (N, 3) metres; groups, instances: (N,) ints.
    """
    pts = np.asarray(points, dtype=np.float64)
    g = np.asarray(groups).astype(np.int64)
    inst = np.asarray(instances).astype(np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(g) != len(pts) or len(inst) != len(pts):
        raise ValueError(f"expected points (N, 3), groups (N,), instances (N,); got {pts.shape}, {g.shape}, {inst.shape}")
    openings = list(layout.doors) + list(layout.windows)
    frames = [_wall_frame(w) for w in layout.walls]
    out = {"group_instance": _group_instance(g, inst, layout)}
    out["furniture_outside_box"] = _furniture_outside(pts, inst, layout, len(layout.walls) + len(openings), tol)
    out["opening_outside_rect"], holes = _openings_outside(pts, inst, layout, openings, frames, tol)
    out["wall_outside_wall"], out["wall_in_hole"] = _walls_outside(pts, inst, layout, frames, holes, tol)
    out["other_in_box"], out["other_in_opening"] = _other_inside(pts[g == OTHER], layout, frames, holes, tol)
    return out


def _box_local(pts: np.ndarray, b) -> tuple:
    """Points in a z-rotated box's frame: ``(lx, ly, dz)``."""
    c, s = np.cos(b.angle_z), np.sin(b.angle_z)
    d = pts - np.array([b.position_x, b.position_y, b.position_z])
    return c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]


def _group_instance(g: np.ndarray, inst: np.ndarray, layout: Layout) -> int:
    """Points whose instance kind does not match the group, or whose instance id is out of range."""
    nw, no = len(layout.walls), len(layout.doors) + len(layout.windows)
    n_inst = nw + no + len(layout.bboxes)
    kind = np.full(n_inst + 1, -1, dtype=np.int64)  # last slot: "no instance"
    kind[:nw] = WALL
    kind[nw:nw + no] = OPENING
    kind[nw + no:n_inst] = FURNITURE
    kind[n_inst] = OTHER
    bad_range = (inst < -1) | (inst >= n_inst)
    safe = np.where((inst < 0) | bad_range, n_inst, inst)
    return int(np.sum(bad_range | (kind[safe] != g)))


def _furniture_outside(pts: np.ndarray, inst: np.ndarray, layout: Layout, first_box: int, tol: float) -> int:
    bad = 0
    for k, b in enumerate(layout.bboxes):
        m = inst == first_box + k
        if not m.any():
            continue
        lx, ly, dz = _box_local(pts[m], b)
        half = np.array([b.scale_x, b.scale_y, b.scale_z]) / 2 + tol
        bad += int(np.sum((np.abs(lx) > half[0]) | (np.abs(ly) > half[1]) | (np.abs(dz) > half[2])))
    return bad


def _openings_outside(pts: np.ndarray, inst: np.ndarray, layout: Layout, openings: list, frames: list,
                      tol: float) -> tuple:
    """``(opening points outside their rectangle, {wall index: [(s0, width, z centre, height)]} holes)``."""
    walls, nw = layout.walls, len(layout.walls)
    wall_index = {w.id: i for i, w in enumerate(walls)}
    bad = 0
    holes: dict[int, list] = {}
    for j, o in enumerate(openings):
        wi = wall_index[o.wall_id]
        a, dvec, nvec, _ = frames[wi]
        s0 = float((np.array([o.position_x, o.position_y]) - a) @ dvec)
        holes.setdefault(wi, []).append((s0, o.width, o.position_z, o.height))
        m = inst == nw + j
        if not m.any():
            continue
        u, n = _local(pts[m, :2], a, dvec, nvec)
        t2 = walls[wi].thickness / 2
        bad += int(np.sum((np.abs(u - s0) > o.width / 2 + tol) | (np.abs(pts[m, 2] - o.position_z) > o.height / 2 + tol)
                          | (np.abs(n) > t2 + tol)))
    return bad, holes


def _walls_outside(pts: np.ndarray, inst: np.ndarray, layout: Layout, frames: list, holes: dict, tol: float) -> tuple:
    """``(wall points outside their slab, wall points inside one of their wall's holes)``."""
    bad_slab = bad_hole = 0
    for i, w in enumerate(layout.walls):
        m = inst == i
        if not m.any():
            continue
        a, dvec, nvec, length = frames[i]
        u, n = _local(pts[m, :2], a, dvec, nvec)
        z = pts[m, 2]
        t2 = w.thickness / 2
        bad_slab += int(np.sum((u < -t2 - tol) | (u > length + t2 + tol) | (np.abs(n) > t2 + tol)
                               | (z < w.az - tol) | (z > w.az + w.height + tol)))
        for s0, width, zc, h in holes.get(i, []):
            bad_hole += int(np.sum((np.abs(u - s0) < width / 2 - tol) & (np.abs(z - zc) < h / 2 - tol)
                                   & (np.abs(n) < t2 + tol)))
    return bad_slab, bad_hole


def _other_inside(po: np.ndarray, layout: Layout, frames: list, holes: dict, tol: float) -> tuple:
    """``(other points strictly inside a box, other points strictly inside a hole)``."""
    in_box = np.zeros(len(po), dtype=bool)
    for b in layout.bboxes:
        lx, ly, dz = _box_local(po, b)
        half = np.array([b.scale_x, b.scale_y, b.scale_z]) / 2 - tol
        in_box |= (np.abs(lx) < half[0]) & (np.abs(ly) < half[1]) & (np.abs(dz) < half[2])
    in_hole = np.zeros(len(po), dtype=bool)
    for wi, hs in holes.items():
        a, dvec, nvec, _ = frames[wi]
        u, n = _local(po[:, :2], a, dvec, nvec)
        t2 = layout.walls[wi].thickness / 2
        for s0, width, zc, h in hs:
            in_hole |= (np.abs(u - s0) < width / 2 - tol) & (np.abs(po[:, 2] - zc) < h / 2 - tol) & (np.abs(n) < t2 - tol)
    return int(in_box.sum()), int(in_hole.sum())
