"""What ``visualize`` logs to rerun, all in the input frame (metres, z up).

Entity paths (``world/`` is declared right-handed, z up):

======================================= =========================================================================
``world/points/original``               the cloud in its own colours (``Points3D``)
``world/points/rgbb``                   the same points in their RGBB code colours (other drawn dark grey)
``world/<role>/walls``                  every wall as a quad from its base to its top (``Mesh3D``, two triangles)
``world/<role>/doors`` / ``windows``    each opening as a thin box on its wall: width x wall thickness x height
``world/<role>/boxes``                  oriented boxes (rotation about z), labelled with their class
======================================= =========================================================================

``<role>`` is ``gt`` (the ``--layout`` ground truth) or ``pred`` (``--pred``), in distinct colours so both can be
shown together and toggled in the viewer's entity tree. :func:`layout_entities` computes the arrays (no rerun
needed, for tests); :func:`log_layout` / :func:`log_cloud` send them.
"""

from __future__ import annotations

import math
from typing import Dict, Optional

import numpy as np

from ..codes import groups_to_codes
from ..layout import Layout

#: entity path templates (``{role}``: gt or pred)
ENTITY_PATHS = {
    "original": "world/points/original",
    "rgbb": "world/points/rgbb",
    "walls": "world/{role}/walls",
    "doors": "world/{role}/doors",
    "windows": "world/{role}/windows",
    "boxes": "world/{role}/boxes",
}
#: RGBA colours per role and kind: ground truth in greens / blues / orange, prediction in magentas / yellow
COLORS = {
    "gt": {"walls": (120, 200, 120, 110), "doors": (40, 90, 255, 255), "windows": (40, 200, 255, 255),
           "boxes": (255, 150, 30, 255)},
    "pred": {"walls": (220, 90, 220, 110), "doors": (255, 40, 120, 255), "windows": (255, 120, 200, 255),
             "boxes": (250, 230, 40, 255)},
}
OTHER_GREY = (90, 90, 90)
MIN_OPENING_DEPTH = 0.02


def _quat_z(angle: float) -> list:
    """xyzw quaternion of a rotation by ``angle`` rad about +z."""
    return [0.0, 0.0, math.sin(angle / 2.0), math.cos(angle / 2.0)]


def code_colors(groups: np.ndarray) -> np.ndarray:
    """(N,) group ids -> (N, 3) uint8 code colours (furniture red, wall green, opening blue, other dark grey)."""
    rgb = np.rint(groups_to_codes(np.asarray(groups)) * 255).astype(np.uint8)
    rgb[np.asarray(groups) == 0] = OTHER_GREY
    return rgb


def layout_entities(layout: Layout) -> Dict[str, Dict[str, np.ndarray]]:
    """The arrays :func:`log_layout` sends, per kind (only kinds the layout has).

    Returns:
        ``walls``: ``vertices`` (4W, 3), ``triangles`` (2W, 3); ``doors`` / ``windows`` / ``boxes``: ``centers``
        (K, 3), ``half_sizes`` (K, 3), ``quaternions`` (K, 4) xyzw, ``labels`` (K,) str.
    """
    out: Dict[str, Dict[str, np.ndarray]] = {}
    if layout.walls:
        verts, tris = [], []
        for i, w in enumerate(layout.walls):
            h = abs(float(w.height))
            a, b = (float(w.ax), float(w.ay), float(w.az)), (float(w.bx), float(w.by), float(w.bz))
            verts += [a, b, (b[0], b[1], b[2] + h), (a[0], a[1], a[2] + h)]
            tris += [(4 * i, 4 * i + 1, 4 * i + 2), (4 * i, 4 * i + 2, 4 * i + 3)]
        out["walls"] = {"vertices": np.asarray(verts, dtype=np.float32), "triangles": np.asarray(tris, dtype=np.uint32),
                        "labels": np.array([f"wall_{w.id}" for w in layout.walls])}
    walls = layout.wall_lookup()
    for kind, items in (("doors", layout.doors), ("windows", layout.windows)):
        rows = []
        for o in items:
            w = walls.get(o.wall_id)
            if w is None:
                continue  # an opening without its wall has no plane to sit on
            angle = math.atan2(float(w.by) - float(w.ay), float(w.bx) - float(w.ax))
            depth = max(abs(float(w.thickness)), MIN_OPENING_DEPTH)
            rows.append((o.center, (abs(float(o.width)) / 2, depth / 2, abs(float(o.height)) / 2), _quat_z(angle),
                         f"{o.entity_label}_{o.id}"))
        if rows:
            out[kind] = _box_rows(rows)
    if layout.bboxes:
        out["boxes"] = _box_rows([(b.center, b.scale / 2, _quat_z(float(b.angle_z)), b.class_name) for b in layout.bboxes])
    return out


def _box_rows(rows) -> Dict[str, np.ndarray]:
    return {
        "centers": np.asarray([r[0] for r in rows], dtype=np.float32),
        "half_sizes": np.asarray([r[1] for r in rows], dtype=np.float32),
        "quaternions": np.asarray([r[2] for r in rows], dtype=np.float32),
        "labels": np.array([r[3] for r in rows]),
    }


def log_layout(rr, layout: Layout, role: str) -> Dict[str, int]:
    """Log a layout under ``world/<role>/...``; returns {entity path: instance count}."""
    counts: Dict[str, int] = {}
    colors = COLORS[role]
    for kind, arrays in layout_entities(layout).items():
        path = ENTITY_PATHS[kind].format(role=role)
        if kind == "walls":
            rr.log(path, rr.Mesh3D(vertex_positions=arrays["vertices"], triangle_indices=arrays["triangles"],
                                   albedo_factor=colors[kind]), static=True)
            counts[path] = len(arrays["labels"])
            continue
        rr.log(path, rr.Boxes3D(centers=arrays["centers"], half_sizes=arrays["half_sizes"],
                                quaternions=[rr.Quaternion(xyzw=q) for q in arrays["quaternions"]],
                                labels=[str(x) for x in arrays["labels"]], colors=colors[kind]), static=True)
        counts[path] = len(arrays["labels"])
    return counts


def log_cloud(rr, points: np.ndarray, colors: np.ndarray, groups: Optional[np.ndarray], radius: float) -> Dict[str, int]:
    """Log the cloud twice: in its own colours and in its code colours (all other when ``groups`` is None)."""
    pts = np.asarray(points, dtype=np.float32)
    g = np.zeros(len(pts), dtype=np.int64) if groups is None else np.asarray(groups)
    rr.log(ENTITY_PATHS["original"], rr.Points3D(pts, colors=np.asarray(colors, dtype=np.uint8), radii=radius),
           static=True)
    rr.log(ENTITY_PATHS["rgbb"], rr.Points3D(pts, colors=code_colors(g), radii=radius), static=True)
    return {ENTITY_PATHS["original"]: len(pts), ENTITY_PATHS["rgbb"]: len(pts)}
