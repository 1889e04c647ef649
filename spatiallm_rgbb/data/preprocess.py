"""SpatialLM-compatible preprocessing that carries the RGBB code through voxelization.

The chain matches SpatialLM's inference preprocessing step by step:

1. positive shift: subtract the per-axis minimum of xyz (metres); that minimum is returned as
   ``offset`` so predictions (made in the shifted frame) can be translated back by ``+offset``;
2. colours from 0..255 to [-1, 1] as ``c / 127.5 - 1``;
3. grid sampling at ``grid_size = 32 m / num_bins`` (num_bins 1280 -> 0.025 m): integer grid
   coordinates ``floor(xyz / grid_size)`` (minus their minimum, clipped to ``num_bins - 1``),
   voxels keyed by the same 64-bit FNV hash, points sorted by key with numpy's default argsort,
   and in each voxel the point at position ``(max count // 2) % count`` of the sorted run is kept
   (the host's test mode: one point per voxel). Rows come out in key order, as in the host.

The code rides along: the code of a voxel comes from *all* the points in it, not from the kept
point. Default rule ``"majority"``: the group with the most points, ties broken by precedence
opening > furniture > wall > other, so openings sharing a voxel 50/50 with a wall survive. See
:mod:`spatiallm_rgbb.data.voxel` for the other rules (``"precedence"``, ``"kept"``). A voxel's
code intensity is the mean intensity of its points of the winning group.

Output rows: float32 ``[grid(3), xyz(3), rgb(3), code(3)]`` = the host's ``point_clouds`` rows with
the 3 code columns appended.

Which point the host keeps depends on numpy's default (unstable) argsort of equal keys; the same
call here reproduces the host's choice under the same numpy build. Codes never depend on it
(except under the ``"kept"`` rule).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np

from ..codes import append_codes, codes_to_groups, groups_to_codes, validate_codes
from .groups import GroupLike
from .voxel import VOXEL_RULES, fnv_hash, voxel_groups

WORLD_EXTENT_M = 32.0
DEFAULT_NUM_BINS = 1280


def grid_size_for(num_bins: int = DEFAULT_NUM_BINS) -> float:
    """Host grid size in metres: 32 m / num_bins (1280 bins -> 0.025 m)."""
    if isinstance(num_bins, bool) or not isinstance(num_bins, (int, float, np.integer, np.floating)) \
            or not np.isfinite(num_bins) or int(num_bins) != num_bins or num_bins < 1:
        raise ValueError(f"num_bins must be a positive integer, got {num_bins!r}")
    return (WORLD_EXTENT_M - 0.0) / int(num_bins)


@dataclass
class Preprocessed:
    """Result of :func:`preprocess_point_cloud` (M voxels kept out of N input points).

    Attributes:
        point_cloud: (M, 12) rows ``[grid(3), xyz(3), rgb(3), code(3)]``; xyz in metres in the
            shifted frame, rgb in [-1, 1], code in {0} or (0, 1] on one channel.
        offset: (3,) float64 metres subtracted by the positive shift (add it to predictions).
        groups: (M,) int64 group id per voxel.
        group_counts: (M, 4) int64 points of each group (other, furniture, wall, opening) per voxel.
        kept_index: (M,) int64 input row of the point kept per voxel.
        inverse: (N,) int64 output row of each input point (-1 for dropped non-finite rows).
        grid_size: metres per voxel.
        num_bins: the host's num_bins.
        num_dropped: input rows dropped for non-finite coordinates (only with drop_nonfinite).
    """

    point_cloud: np.ndarray
    offset: np.ndarray
    groups: np.ndarray
    group_counts: np.ndarray
    kept_index: np.ndarray
    inverse: np.ndarray
    grid_size: float
    num_bins: int
    num_dropped: int = 0

    @property
    def codes(self) -> np.ndarray:
        """(M, 3) the code columns."""
        return self.point_cloud[:, 9:12]

    @property
    def host_rows(self) -> np.ndarray:
        """(M, 9) the rows SpatialLM itself would build (no code columns)."""
        return self.point_cloud[:, :9]

    def tensor(self, batch: bool = True, device=None):
        """The rows as a torch float tensor: (1, M, 12) (``batch=True``, as the host's stack) or (M, 12)."""
        import torch

        t = torch.as_tensor(np.ascontiguousarray(self.point_cloud))
        if device is not None:
            t = t.to(device)
        return t.unsqueeze(0) if batch else t


def _check_points(points: np.ndarray, where: str) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{where}: points must have shape (N, 3), got {p.shape}")
    if p.shape[0] == 0:
        raise ValueError(f"{where}: the point cloud is empty (0 points)")
    if p.dtype.kind not in "iuf":
        raise ValueError(f"{where}: points must be real numbers, got dtype {p.dtype}")
    return p.astype(np.float64, copy=True)


def nonfinite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) bool: rows with a NaN or infinite coordinate."""
    return ~np.isfinite(np.asarray(points, dtype=np.float64)).all(axis=1)


def _check_options(rule: str, intensity: float, num_bins: int, both_groups_and_codes: bool) -> None:
    if rule not in VOXEL_RULES:
        raise ValueError(f"voxel rule must be one of {VOXEL_RULES}, got {rule!r}")
    if isinstance(intensity, bool) or not isinstance(intensity, (int, float, np.integer, np.floating)) \
            or not 0.0 < float(intensity) <= 1.0:
        raise ValueError(f"intensity must be a number in (0, 1], got {intensity!r}")
    grid_size_for(num_bins)
    if both_groups_and_codes:
        raise ValueError("give groups or codes, not both")


def _checked_colors(colors: Optional[np.ndarray], n: int, where: str) -> np.ndarray:
    """(n, 3) float64 colours on 0..255 (black without colours, as SpatialLM), checked."""
    if colors is None:
        return np.zeros((n, 3), dtype=np.float64)
    c = np.asarray(colors)
    if c.dtype.kind not in "iuf":
        raise ValueError(f"{where}: colours must be numbers on the 0..255 scale, got dtype {c.dtype}")
    if c.shape != (n, 3):
        raise ValueError(f"{where}: colours have shape {c.shape}, expected ({n}, 3) to match the points")
    c = c.astype(np.float64)
    bad = ~np.isfinite(c).all(axis=1) | (c < 0).any(axis=1) | (c > 255).any(axis=1)
    if bad.any():
        raise ValueError(
            f"{where}: {int(bad.sum())} of {n} colours are outside 0..255 or not finite "
            f"(first at row {int(np.flatnonzero(bad)[0])}); colours must be on the 0..255 scale"
        )
    return c


def _point_groups(groups: Optional[np.ndarray], codes: Optional[np.ndarray], n: int, where: str) -> tuple:
    """``((n,) int64 group ids, (n,) float64 code intensity)`` from groups, codes or neither (all black)."""
    if codes is not None:
        k = np.asarray(codes)
        if k.dtype.kind not in "iuf":
            raise ValueError(f"{where}: codes must be numbers, got dtype {k.dtype}")
        k = k.astype(np.float64)
        if k.shape != (n, 3):
            raise ValueError(f"{where}: codes have shape {k.shape}, expected ({n}, 3) to match the points")
        validate_codes(k, where=f"{where} codes")
        g = codes_to_groups(k)
        return g, np.where(g > 0, k.max(axis=1), 1.0)
    if groups is not None:
        g = np.asarray(groups)
        if g.dtype.kind not in "iuf":
            raise ValueError(f"{where}: group ids must be integers 0..3, got dtype {g.dtype}")
        if g.shape != (n,):
            raise ValueError(f"{where}: {g.shape[0] if g.ndim else 'scalar'} group labels for {n} points; "
                             f"expected shape ({n},)")
        groups_to_codes(g)  # validates ids 0..3
        return g.astype(np.int64), np.ones(n, dtype=np.float64)
    return np.zeros(n, dtype=np.int64), np.ones(n, dtype=np.float64)


def _finite_rows(p: np.ndarray, drop_nonfinite: bool, where: str) -> np.ndarray:
    """Indices of the rows with finite coordinates (all of them, or an error naming the first bad row unless
    ``drop_nonfinite``)."""
    n = p.shape[0]
    bad = nonfinite_rows(p)
    num_bad = int(bad.sum())
    if not num_bad:
        return np.arange(n)
    if not drop_nonfinite:
        raise ValueError(
            f"{where}: {num_bad} of {n} points have non-finite coordinates (first at row "
            f"{int(np.flatnonzero(bad)[0])}); clean them or pass drop_nonfinite=True to drop and count them"
        )
    if bad.all():
        raise ValueError(f"{where}: all {n} points have non-finite coordinates")
    return np.flatnonzero(~bad)


def _voxel_codes(vgroups: np.ndarray, counts: np.ndarray, inverse: np.ndarray, kept: np.ndarray, g: np.ndarray,
                 point_intensity: np.ndarray, rule: str) -> np.ndarray:
    """(m, 3) code of each voxel: its group at the intensity of the kept point (``rule="kept"``) or the mean
    intensity of the points of the winning group."""
    m = len(vgroups)
    if rule == "kept":
        vint = point_intensity[kept]
    else:
        sums = np.bincount(inverse * 4 + g, weights=point_intensity, minlength=m * 4).reshape(m, 4)
        won = counts[np.arange(m), vgroups]
        vint = np.where(won > 0, sums[np.arange(m), vgroups] / np.maximum(won, 1), 1.0)
    return groups_to_codes(vgroups).astype(np.float64) * vint[:, None]


def _grid_sample(coord: np.ndarray, grid_size: float, num_bins: int, sample_rng: Optional[np.random.Generator]):
    """SpatialLM's ``GridSample``: ``(grid (n, 3), kept point per voxel (m,), voxel of each point (n,), m)``; test
    mode keeps the middle point of each voxel, train mode (``sample_rng``) a random one."""
    grid = np.floor(coord / np.array(grid_size)).astype(np.int64)
    grid -= grid.min(axis=0)
    grid = np.clip(grid, 0, num_bins - 1)
    key = fnv_hash(grid)
    idx_sort = np.argsort(key)
    _, inv_sorted, count = np.unique(key[idx_sort], return_inverse=True, return_counts=True)
    inv_sorted = inv_sorted.reshape(-1)
    start = np.cumsum(np.insert(count, 0, 0)[:-1])
    pick = (count.max() // 2) if sample_rng is None else sample_rng.integers(0, count.max(), count.size)
    kept_local = idx_sort[start + pick % count]
    inverse_local = np.empty(len(idx_sort), dtype=np.int64)
    inverse_local[idx_sort] = inv_sorted
    return grid, kept_local, inverse_local, len(count)


def preprocess_point_cloud(
    points: np.ndarray,
    colors: Optional[np.ndarray] = None,
    groups: Optional[np.ndarray] = None,
    codes: Optional[np.ndarray] = None,
    num_bins: int = DEFAULT_NUM_BINS,
    rule: str = "majority",
    precedence: Union[str, Sequence[GroupLike], None] = None,
    intensity: float = 1.0,
    drop_nonfinite: bool = False,
    dtype=np.float32,
    where: str = "point cloud",
    sample_rng: Optional[np.random.Generator] = None,
) -> Preprocessed:
    """Points (+ colours + groups or codes) -> host ``point_clouds`` rows with the code columns.

    Args:
        points: (N, 3) xyz in metres.
        colors: (N, 3) colours on the 0..255 scale (uint8 or float); None -> black, as SpatialLM
            does for a cloud without colours.
        groups: (N,) group ids 0..3; or give ``codes`` instead; neither -> every point black.
        codes: (N, 3) RGBB codes (intensity-scaled codes allowed).
        num_bins: host num_bins; grid size 32 m / num_bins.
        rule: voxel code rule, ``"majority"`` (default), ``"precedence"`` or ``"kept"``.
        precedence: tie / claim precedence, highest first (default opening, furniture, wall).
        intensity: s in (0, 1] multiplying the code (applied on top of ``codes``' own intensity).
        drop_nonfinite: drop (and count) rows with NaN / inf coordinates instead of raising.
        dtype: dtype of the rows (float32 by default).
        where: a name (e.g. the file) for error messages.
        sample_rng: None: test-mode grid sampling (the middle point of each voxel, SpatialLM's inference).
            A generator: train-mode grid sampling (SpatialLM's ``GridSample(mode="train")``: one random point per
            voxel, fresh per call); use ``rule="kept"`` so each voxel's code is the code of the point it keeps.

    Raises:
        ValueError: empty cloud, wrong shapes, mismatched lengths, non-finite coordinates,
            colours outside 0..255, invalid codes.
    """
    p = _check_points(points, where)
    n = p.shape[0]
    _check_options(rule, intensity, num_bins, groups is not None and codes is not None)
    c = _checked_colors(colors, n, where)
    g, point_intensity = _point_groups(groups, codes, n, where)

    rows = _finite_rows(p, drop_nonfinite, where)
    num_dropped = n - len(rows)
    if num_dropped:
        p, c, g, point_intensity = p[rows], c[rows], g[rows], point_intensity[rows]

    # 1. positive shift; 2. colours to [-1, 1]; 3. grid sampling
    offset = p.min(axis=0)
    coord = p - offset
    rgb = c / 127.5 - 1.0
    grid_size = grid_size_for(num_bins)
    grid, kept_local, inverse_local, m = _grid_sample(coord, grid_size, int(num_bins), sample_rng)

    vgroups, counts = voxel_groups(inverse_local, g, m, rule=rule, precedence=precedence, kept_index=kept_local)
    vcodes = _voxel_codes(vgroups, counts, inverse_local, kept_local, g, point_intensity, rule) * float(intensity)

    host = np.concatenate([grid[kept_local].astype(np.float64), coord[kept_local], rgb[kept_local]], axis=1)
    rows_out = append_codes(host.astype(dtype), vcodes.astype(dtype))

    inverse = np.full(n, -1, dtype=np.int64)
    inverse[rows] = inverse_local
    return Preprocessed(
        point_cloud=rows_out,
        offset=offset,
        groups=vgroups,
        group_counts=counts,
        kept_index=rows[kept_local],
        inverse=inverse,
        grid_size=grid_size,
        num_bins=int(num_bins),
        num_dropped=num_dropped,
    )
