"""SpatialLM's training augmentation, with its numbers, for the plugin's own data path (:class:`LayoutDataset`).

What SpatialLM's tuner does to every training sample (``spatiallm/tuner/data/mm_plugin.py``), reproduced here on
the project's own :class:`~spatiallm_rgbb.layout.Layout` (no SpatialLM import):

1. a rotation about +z by ``angle_z``: any angle U(0, 2 pi) with ``random_rotation``, else one of 0, pi/2, pi,
   3 pi/2 (:data:`RIGHT_ANGLES`);
2. a scale ``s`` ~ U(0.75, 1.25) (:data:`SCALE_RANGE`);
   both about the cloud's bounding-box centre ``c``: ``p' = R(angle_z) ((p - c) s) + c``; the layout moves alike
   (walls' end points, heights and thicknesses, openings' positions, widths and heights, boxes' centres, extents
   and yaw; a box's yaw is wrapped to [-pi, pi) and folded by its symmetry: pi, or pi/2 for a square footprint);
3. boxes holding at most 100 of the moved points (:data:`MIN_BOX_POINTS`, counted inside the box grown by 0.15 m,
   :data:`BOX_FILTER_MARGIN`) are dropped from the target;
4. train-mode grid sampling: ONE RANDOM point per voxel (see ``preprocess_point_cloud(sample_rng=...)``); its
   code is the code of that very point (rule ``"kept"``).

SpatialLM's optional colour / jitter / elastic augmentations (``do_augmentation``) are not reproduced here; the
recipe command (``spatiallm-rgbb train``) runs SpatialLM's own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..layout import Layout
from ..layout.entities import rotation_z

SCALE_RANGE = (0.75, 1.25)
RIGHT_ANGLES = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)
MIN_BOX_POINTS = 100
BOX_FILTER_MARGIN = 0.15


@dataclass(frozen=True)
class Augmentation:
    """One draw: rotate by ``angle_z`` radians and scale by ``scaling`` about ``center`` (3,) metres."""

    angle_z: float
    scaling: float
    center: np.ndarray

    def matrix(self) -> np.ndarray:
        """(3, 3) the rotation about +z."""
        return rotation_z(self.angle_z)


def draw_augmentation(points: np.ndarray, rng: np.random.Generator, random_rotation: bool = False) -> Augmentation:
    """SpatialLM's draw for a cloud ``points`` (N, 3) metres (see the module docstring)."""
    p = np.asarray(points, dtype=np.float64)
    angle = float(rng.random() * 2.0 * math.pi) if random_rotation else float(rng.choice(RIGHT_ANGLES))
    scaling = float(rng.uniform(*SCALE_RANGE))
    center = (p.min(axis=0) + p.max(axis=0)) / 2.0
    return Augmentation(angle, scaling, center)


def transform_points(points: np.ndarray, aug: Augmentation) -> np.ndarray:
    """(N, 3) metres: ``R ((p - c) s) + c``; row i stays row i (codes and colours follow by index)."""
    p = np.asarray(points, dtype=np.float64)
    return ((p - aug.center) * aug.scaling) @ aug.matrix().T + aug.center


def _box_yaw(angle: float, scale_x: float, scale_y: float) -> float:
    """SpatialLM's box yaw after a rotation: wrapped to [-pi, pi), folded by the footprint's symmetry."""
    angle = (angle + math.pi) % (2.0 * math.pi) - math.pi
    symmetry = math.pi / 2.0 if math.isclose(scale_x, scale_y, abs_tol=1e-3) else math.pi
    return (angle + math.pi) % symmetry - math.pi


def transform_layout(layout: Layout, aug: Augmentation) -> Layout:
    """A copy of the metric ``layout`` moved like the points by :func:`transform_points`."""
    out = layout.copy()
    rot, s, c = aug.matrix(), aug.scaling, aug.center
    move = lambda x, y, z: rot @ ((np.array([x, y, z], dtype=float) - c) * s) + c  # noqa: E731
    for w in out.walls:
        w.ax, w.ay, w.az = (float(v) for v in move(w.ax, w.ay, w.az))
        w.bx, w.by, w.bz = (float(v) for v in move(w.bx, w.by, w.bz))
        w.height, w.thickness = float(w.height * s), float(w.thickness * s)
    for o in list(out.doors) + list(out.windows):
        o.position_x, o.position_y, o.position_z = (float(v) for v in move(o.position_x, o.position_y, o.position_z))
        o.width, o.height = float(o.width * s), float(o.height * s)
    for b in out.bboxes:
        b.position_x, b.position_y, b.position_z = (float(v) for v in move(b.position_x, b.position_y, b.position_z))
        b.scale_x, b.scale_y, b.scale_z = float(b.scale_x * s), float(b.scale_y * s), float(b.scale_z * s)
        b.angle_z = float(_box_yaw(float(b.angle_z) + aug.angle_z, b.scale_x, b.scale_y))
    return out


def drop_sparse_boxes(layout: Layout, points: np.ndarray, min_points: int = MIN_BOX_POINTS,
                      margin: float = BOX_FILTER_MARGIN) -> Layout:
    """A copy of ``layout`` keeping only boxes with MORE than ``min_points`` of ``points`` (N, 3) inside the box
    grown by ``margin`` metres per side (SpatialLM's ``filter_empty_bboxes``, including its test frame: it turns
    the offsets by +yaw, which is the box frame for yaw 0, pi/2, pi, ... and square boxes)."""
    out = layout.copy()
    p = np.asarray(points, dtype=np.float64)
    kept = []
    for b in out.bboxes:
        local = (p - b.center) @ b.rotation().T  # R (p - c), exactly as SpatialLM's filter computes it
        half = b.scale / 2.0 + margin
        if int(np.all(np.abs(local) <= half, axis=1).sum()) > min_points:
            kept.append(b)
    out.bboxes = kept
    return out


def augment_scene(points: np.ndarray, layout: Layout, rng: np.random.Generator, random_rotation: bool = False,
                  aug: Optional[Augmentation] = None):
    """Steps 1-3 of the module docstring: ``(points' (N, 3), layout', Augmentation)``; rows keep their order."""
    aug = draw_augmentation(points, rng, random_rotation) if aug is None else aug
    moved = transform_points(points, aug)
    return moved, drop_sparse_boxes(transform_layout(layout, aug), moved), aug


__all__ = ["Augmentation", "BOX_FILTER_MARGIN", "MIN_BOX_POINTS", "RIGHT_ANGLES", "SCALE_RANGE", "augment_scene",
           "draw_augmentation", "drop_sparse_boxes", "transform_layout", "transform_points"]
