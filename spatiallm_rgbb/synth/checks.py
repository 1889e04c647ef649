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
    
    Long on purpose (over 80 lines): one check per label kind, each a few lines, read top to bottom.
    """
    pts = np.asarray(points, dtype=np.float64)
    g = np.asarray(groups).astype(np.int64)
    inst = np.asarray(instances).astype(np.int64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(g) != len(pts) or len(inst) != len(pts):
        raise ValueError(f"expected points (N, 3), groups (N,), instances (N,); got {pts.shape}, {g.shape}, {inst.shape}")
    walls, doors, windows, boxes = layout.walls, layout.doors, layout.windows, layout.bboxes
    nw, nd, nwin = len(walls), len(doors), len(windows)
    openings = list(doors) + list(windows)
    n_inst = nw + len(openings) + len(boxes)
    kind = np.full(n_inst + 1, -1, dtype=np.int64)  # last slot: "no instance"
    kind[:nw] = WALL
    kind[nw:nw + nd + nwin] = OPENING
    kind[nw + nd + nwin:n_inst] = FURNITURE
    kind[n_inst] = OTHER
    bad_range = (inst < -1) | (inst >= n_inst)
    safe = np.where((inst < 0) | bad_range, n_inst, inst)
    out = {"group_instance": int(np.sum(bad_range | (kind[safe] != g)))}

    wall_index = {w.id: i for i, w in enumerate(walls)}
    frames = [_wall_frame(w) for w in walls]

    # furniture in its box
    bad = 0
    for k, b in enumerate(boxes):
        m = inst == nw + len(openings) + k
        if not m.any():
            continue
        c, s = np.cos(b.angle_z), np.sin(b.angle_z)
        d = pts[m] - np.array([b.position_x, b.position_y, b.position_z])
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        half = np.array([b.scale_x, b.scale_y, b.scale_z]) / 2 + tol
        bad += int(np.sum((np.abs(lx) > half[0]) | (np.abs(ly) > half[1]) | (np.abs(d[:, 2]) > half[2])))
    out["furniture_outside_box"] = bad

    # openings in their rectangle; collect holes per wall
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
    out["opening_outside_rect"] = bad

    # walls in their slab, not in their holes
    bad_slab = bad_hole = 0
    for i, w in enumerate(walls):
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
    out["wall_outside_wall"] = bad_slab
    out["wall_in_hole"] = bad_hole

    # "other" points not strictly inside a box or a hole
    other = np.flatnonzero(g == OTHER)
    po = pts[other]
    in_box = np.zeros(len(other), dtype=bool)
    for b in boxes:
        c, s = np.cos(b.angle_z), np.sin(b.angle_z)
        d = po - np.array([b.position_x, b.position_y, b.position_z])
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        half = np.array([b.scale_x, b.scale_y, b.scale_z]) / 2 - tol
        in_box |= (np.abs(lx) < half[0]) & (np.abs(ly) < half[1]) & (np.abs(d[:, 2]) < half[2])
    out["other_in_box"] = int(in_box.sum())
    in_hole = np.zeros(len(other), dtype=bool)
    for wi, hs in holes.items():
        a, dvec, nvec, _ = frames[wi]
        u, n = _local(po[:, :2], a, dvec, nvec)
        t2 = walls[wi].thickness / 2
        for s0, width, zc, h in hs:
            in_hole |= (np.abs(u - s0) < width / 2 - tol) & (np.abs(po[:, 2] - zc) < h / 2 - tol) & (np.abs(n) < t2 - tol)
    out["other_in_opening"] = int(in_hole.sum())
    return out
