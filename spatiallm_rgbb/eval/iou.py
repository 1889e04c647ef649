"""IoU of SpatialLM's evaluation: oriented 3D boxes and thin planar rectangles (walls, doors, windows).

Both reproduce SpatialLM's ``eval.py`` numerically (numpy + shapely, without the ``bbox`` package):

Boxes (``bbox.metrics.iou_3d`` of bbox 0.9.4, as SpatialLM calls it):
  footprint intersection area of the two z-rotated rectangles times the z overlap, over the union
  volume; NaN/inf -> 0; the result is rounded to 5 decimals. Its z overlap is taken between the
  intervals ``[cz - h, cz]`` although ``cz`` is the box centre, i.e. both boxes are shifted down by
  half their height. For boxes with equal bottoms (e.g. everything standing on the floor) this equals
  the true overlap; for boxes whose bottoms differ it does not. ``corrected_z=True`` uses the true
  intervals ``[cz - h/2, cz + h/2]``.

Planes (``calc_thin_bbox_iou_2d``): two (4, 3) rectangles are compared only when their normals are
  parallel (|n1 x n2| / (|n1||n2|) < sin 5 deg) and the signed distance ``(q1 - p1) . n1 / |n1|`` of
  the second rectangle's first corner from the first's plane is below 0.2 m. SpatialLM takes no
  absolute value, so a parallel rectangle on the negative side of the plane passes at any distance;
  ``corrected_distance=True`` uses ``|distance|``. Both rectangles are projected onto the second's
  plane (origin at its first corner, axes along its first edge and the orthogonalised fourth-corner
  edge) and the shapely polygon IoU is returned. SpatialLM asserts ``|n1| * |n2| > 1e-6`` (a
  zero-area rectangle aborts its script); here that raises :class:`DegeneratePlaneError`.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from shapely.geometry import Polygon

from ..layout.entities import Bbox, box_corners

PARALLEL_TOLERANCE: float = math.sin(math.radians(5))
DISTANCE_TOLERANCE: float = 0.2
ZERO_TOLERANCE: float = 1e-6
MINIMUM_SCALE: float = 0.1


class DegeneratePlaneError(ValueError):
    """A rectangle pair whose normal lengths multiply to <= 1e-6 (SpatialLM's script asserts there)."""


def with_minimum_scale(boxes: Sequence[Bbox], minimum_scale: float = MINIMUM_SCALE) -> list[Bbox]:
    """Copies of ``boxes`` with every scale raised to at least ``minimum_scale`` metres (SpatialLM
    applies 0.1 m to predictions and ground truth before matching)."""
    out = []
    for b in boxes:
        out.append(
            Bbox(
                b.id, b.class_name, b.position_x, b.position_y, b.position_z, b.angle_z,
                max(b.scale_x, minimum_scale), max(b.scale_y, minimum_scale), max(b.scale_z, minimum_scale),
            )
        )
    return out


def _footprints(boxes: Sequence[Bbox]) -> list[Polygon]:
    if not boxes:
        return []
    corners = box_corners(
        np.array([b.center for b in boxes]),
        np.array([b.scale for b in boxes]),
        np.array([float(b.angle_z) for b in boxes]),
    )
    return [Polygon(c[:4, :2]) for c in corners]


def box_iou_matrix(preds: Sequence[Bbox], gts: Sequence[Bbox], corrected_z: bool = False) -> np.ndarray:
    """(P, G) float64 matrix of 3D IoU between z-rotated boxes, entry [i, j] = IoU(preds[i], gts[j]),
    computed as SpatialLM's ``iou_3d`` does (see the module docstring). No minimum scale is applied
    here: use :func:`with_minimum_scale` first, as the evaluation does."""
    out = np.zeros((len(preds), len(gts)), dtype=np.float64)
    if not preds or not gts:
        return out
    fp, fg = _footprints(preds), _footprints(gts)
    for i, (a, pa) in enumerate(zip(preds, fp)):
        for j, (b, pb) in enumerate(zip(gts, fg)):
            out[i, j] = _box_iou(a, pa, b, pb, corrected_z)
    return out


def box_iou_3d(a: Bbox, b: Bbox, corrected_z: bool = False) -> float:
    """3D IoU of two z-rotated boxes (SpatialLM's rounding to 5 decimals and z convention)."""
    pa, pb = _footprints([a, b])
    return _box_iou(a, pa, b, pb, corrected_z)


def _box_iou(a: Bbox, pa: Polygon, b: Bbox, pb: Polygon, corrected_z: bool) -> float:
    if not pa.intersects(pb):
        return 0.0
    area = pa.intersection(pb).area
    if corrected_z:
        dz = min(a.position_z + a.scale_z / 2, b.position_z + b.scale_z / 2) - max(
            a.position_z - a.scale_z / 2, b.position_z - b.scale_z / 2
        )
    else:  # bbox 0.9.4: intervals [cz - h, cz] with cz the centre
        dz = min(a.position_z, b.position_z) - max(a.position_z - a.scale_z, b.position_z - b.scale_z)
    inter = area * max(0.0, dz)
    union = a.scale_x * a.scale_y * a.scale_z + b.scale_x * b.scale_y * b.scale_z - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.float64(inter) / np.float64(union)
    if not np.isfinite(iou):
        return 0.0
    return float(np.round(iou, 5))


def plane_normal(corners: np.ndarray) -> np.ndarray:
    """(3,) un-normalised normal ``(c1 - c0) x (c2 - c0)`` of a (4, 3) rectangle."""
    c = np.asarray(corners, dtype=float)
    return np.cross(c[1] - c[0], c[2] - c[0])


def planes_parallel_and_close(
    corners_1: np.ndarray,
    corners_2: np.ndarray,
    parallel_tolerance: float = PARALLEL_TOLERANCE,
    dist_tolerance: float = DISTANCE_TOLERANCE,
    corrected_distance: bool = False,
) -> bool:
    """SpatialLM's plane test (signed distance unless ``corrected_distance``); corners (4, 3) metres.
    Raises :class:`DegeneratePlaneError` when ``|n1| * |n2| <= 1e-6``."""
    c1, c2 = np.asarray(corners_1, dtype=float), np.asarray(corners_2, dtype=float)
    n1, n2 = plane_normal(c1), plane_normal(c2)
    l1, l2 = float(np.linalg.norm(n1)), float(np.linalg.norm(n2))
    if not l1 * l2 > ZERO_TOLERANCE:
        raise DegeneratePlaneError(
            f"rectangle normal lengths {l1:.3g} * {l2:.3g} <= {ZERO_TOLERANCE:g} (zero-area wall/door/window)"
        )
    sin_angle = float(np.linalg.norm(np.cross(n1, n2))) / (l1 * l2)
    dist = float(np.dot(c2[0] - c1[0], n1)) / l1
    if corrected_distance:
        dist = abs(dist)
    return sin_angle < parallel_tolerance and dist < dist_tolerance


def plane_iou_2d(
    corners_1: np.ndarray,
    corners_2: np.ndarray,
    parallel_tolerance: float = PARALLEL_TOLERANCE,
    dist_tolerance: float = DISTANCE_TOLERANCE,
    corrected_distance: bool = False,
) -> float:
    """IoU of two thin rectangles (4, 3) projected on the plane of ``corners_2`` (0 when the planes
    are not parallel and close); see the module docstring. Returns a Python float (float64)."""
    if not planes_parallel_and_close(corners_1, corners_2, parallel_tolerance, dist_tolerance, corrected_distance):
        return 0.0
    c1, c2 = np.asarray(corners_1, dtype=float), np.asarray(corners_2, dtype=float)
    origin = c2[0]
    v1, v2 = c2[1] - origin, c2[3] - origin
    basis1 = v1 / np.linalg.norm(v1)
    orth = v2 - np.dot(v2, basis1) * basis1
    basis2 = orth / np.linalg.norm(orth)
    basis = np.stack([basis1, basis2], axis=1)  # (3, 2)
    poly1 = Polygon((c1 - origin) @ basis)
    poly2 = Polygon((c2 - origin) @ basis)
    if not poly1.intersects(poly2):
        return 0.0
    union = poly1.union(poly2).area
    return float(poly1.intersection(poly2).area / union) if union > 0 else 0.0


def plane_iou_matrix(
    pred_corners: Sequence[np.ndarray],
    gt_corners: Sequence[np.ndarray],
    parallel_tolerance: float = PARALLEL_TOLERANCE,
    dist_tolerance: float = DISTANCE_TOLERANCE,
    corrected_distance: bool = False,
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """(P, G) IoU matrix of thin rectangles and the (i, j) pairs that were degenerate.

    The matrix is float32: SpatialLM stores these Python-float IoUs with ``torch.as_tensor`` (default
    dtype float32) before thresholding, and this keeps the same rounding. Entry [i, j] compares
    ``pred_corners[i]`` (the plane whose distance is measured from) with ``gt_corners[j]`` (the plane
    projected on); SpatialLM's ``Tensor.resize(P, G)`` of its pred-major product list is exactly this
    row-major layout. Degenerate pairs (where SpatialLM's script would abort) get IoU 0.
    """
    out = np.zeros((len(pred_corners), len(gt_corners)), dtype=np.float32)
    degenerate: list[tuple[int, int]] = []
    for i, c1 in enumerate(pred_corners):
        for j, c2 in enumerate(gt_corners):
            try:
                out[i, j] = plane_iou_2d(c1, c2, parallel_tolerance, dist_tolerance, corrected_distance)
            except DegeneratePlaneError:
                degenerate.append((i, j))
    return out, degenerate
