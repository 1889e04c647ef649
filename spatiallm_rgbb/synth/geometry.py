"""Vectorized geometry helpers of the scene generator: z-rotated boxes, rectangle sampling, blobs.

Conventions: metres, radians, z up. A z-rotated box is ``(center (3,), half (3,), yaw)``; a point
``p`` is in its frame at ``R(-yaw) (p - center)``.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np


def wrap_angle(theta: float) -> float:
    """Angle in radians wrapped to [-pi, pi)."""
    return (float(theta) + math.pi) % (2.0 * math.pi) - math.pi


def rot2(theta: float) -> np.ndarray:
    """(2, 2) rotation matrix by ``theta`` radians."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def box_footprint(center_xy: np.ndarray, size_xy: np.ndarray, yaw: float) -> np.ndarray:
    """(4, 2) counter-clockwise corners of a z-rotated rectangle (full extents ``size_xy``)."""
    hx, hy = 0.5 * float(size_xy[0]), 0.5 * float(size_xy[1])
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ rot2(yaw).T + np.asarray(center_xy, dtype=float)[None, :2]


def inside_boxes_mask(
    points: np.ndarray,
    centers: np.ndarray,
    halfs: np.ndarray,
    yaws: np.ndarray,
    pad: float | np.ndarray = 0.0,
    point_owner: Optional[np.ndarray] = None,
    box_owner: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Which points lie inside any of B z-rotated boxes (each grown by ``pad`` m on every side).

    Args:
        points: (N, 3) metres.
        centers, halfs: (B, 3) box centres and half extents (m); yaws: (B,) radians.
        pad: scalar or (B,) margin added to every half extent (negative shrinks).
        point_owner, box_owner: optional (N,) and (B,) integer ids; a point is never tested against a
            box with the same id (its own surface).

    Returns:
        (N,) bool mask. Work is limited to the points in each box's x-range (points sorted once).
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    out = np.zeros(n, dtype=bool)
    nb = len(centers)
    if n == 0 or nb == 0:
        return out
    pads = np.broadcast_to(np.asarray(pad, dtype=np.float64), (nb,))
    order = np.argsort(pts[:, 0], kind="stable")
    xs = pts[order, 0]
    cos, sin = np.cos(yaws), np.sin(yaws)
    ext_x = np.abs(cos) * (halfs[:, 0] + pads) + np.abs(sin) * (halfs[:, 1] + pads)
    lo = np.searchsorted(xs, centers[:, 0] - ext_x, side="left")
    hi = np.searchsorted(xs, centers[:, 0] + ext_x, side="right")
    for b in range(nb):
        if hi[b] <= lo[b]:
            continue
        idx = order[lo[b]:hi[b]]
        d = pts[idx] - centers[b]
        lx = cos[b] * d[:, 0] + sin[b] * d[:, 1]
        ly = -sin[b] * d[:, 0] + cos[b] * d[:, 1]
        h = halfs[b] + pads[b]
        m = (np.abs(lx) <= h[0]) & (np.abs(ly) <= h[1]) & (np.abs(d[:, 2]) <= h[2])
        if point_owner is not None and box_owner is not None:
            m &= point_owner[idx] != box_owner[b]
        out[idx[m]] = True
    return out


def sample_rectangles(
    origins: np.ndarray,
    us: np.ndarray,
    vs: np.ndarray,
    densities: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Uniform random points on F planar rectangles ``origin + a u + b v``, a, b in [0, 1].

    Args:
        origins, us, vs: (F, 3) a corner and two orthogonal edge vectors (m).
        densities: (F,) points per m^2; the count per face is Poisson(area * density).
        rng: the scene's generator.

    Returns:
        points (M, 3) float64 and face index (M,) int64.
    """
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    us = np.asarray(us, dtype=np.float64).reshape(-1, 3)
    vs = np.asarray(vs, dtype=np.float64).reshape(-1, 3)
    if len(origins) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    area = np.linalg.norm(us, axis=1) * np.linalg.norm(vs, axis=1)
    counts = rng.poisson(np.maximum(area * np.asarray(densities, dtype=np.float64), 0.0))
    face = np.repeat(np.arange(len(origins), dtype=np.int64), counts)
    ab = rng.random((len(face), 2))
    pts = origins[face] + ab[:, :1] * us[face] + ab[:, 1:] * vs[face]
    return pts, face


def sample_polygon(polygon, z: float, density: float, rng: np.random.Generator) -> np.ndarray:
    """Uniform random points (M, 3) on a horizontal shapely polygon at height ``z`` (m).

    Rejection sampling in the bounding box: Poisson(bbox area * density) candidates, those inside kept.
    """
    import shapely

    if polygon.is_empty:
        return np.zeros((0, 3))
    x0, y0, x1, y1 = polygon.bounds
    n = int(rng.poisson(max((x1 - x0) * (y1 - y0) * density, 0.0)))
    xy = rng.random((n, 2)) * np.array([x1 - x0, y1 - y0]) + np.array([x0, y0])
    keep = shapely.contains_xy(polygon, xy[:, 0], xy[:, 1])
    xy = xy[keep]
    return np.column_stack([xy, np.full(len(xy), float(z))])


def blob_mask(points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(N,) bool: points within ``radii`` (K,) m of any of the K ``centers`` (K, 3)."""
    pts = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(pts), dtype=bool)
    if len(pts) == 0 or len(centers) == 0:
        return out
    order = np.argsort(pts[:, 0], kind="stable")
    xs = pts[order, 0]
    lo = np.searchsorted(xs, centers[:, 0] - radii, side="left")
    hi = np.searchsorted(xs, centers[:, 0] + radii, side="right")
    for k in range(len(centers)):
        idx = order[lo[k]:hi[k]]
        d2 = np.sum((pts[idx] - centers[k]) ** 2, axis=1)
        out[idx[d2 <= radii[k] ** 2]] = True
    return out
