"""PNG preview of an RGBB-coloured cloud: a top view and an oblique view side by side.

Points are drawn in their code colour (furniture red, wall green, opening blue, scaled by the code
intensity); black (other) points are drawn dark grey so they show on the white background. Draw
order is other (smaller), wall, furniture, opening, so thin openings stay visible on top. A legend gives each group's point count.
Rendering uses matplotlib's Agg canvas directly (no global backend switch, no display needed).
"""

from __future__ import annotations

import os
from typing import Optional, Tuple, Union

import numpy as np

from ..codes import GROUP_NAMES, codes_to_groups, groups_to_codes, validate_codes

OTHER_GREY = (0.35, 0.35, 0.35)
PathLike = Union[str, os.PathLike]


def point_colors(codes: np.ndarray) -> np.ndarray:
    """(N, 3) codes -> (N, 3) RGB floats in [0, 1] for drawing (black -> dark grey)."""
    c = np.clip(np.asarray(codes, dtype=np.float64), 0.0, 1.0)
    rgb = c.copy()
    black = ~(c > 0).any(axis=1)
    rgb[black] = OTHER_GREY
    return rgb


def _subsample(n: int, max_points: int, seed: int) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))


def render_preview(
    path: PathLike,
    points: np.ndarray,
    groups: Optional[np.ndarray] = None,
    codes: Optional[np.ndarray] = None,
    title: Optional[str] = None,
    max_points: int = 200_000,
    seed: int = 0,
    figsize: Tuple[float, float] = (12.0, 6.0),
    dpi: int = 110,
    elev: float = 35.0,
    azim: float = -60.0,
) -> str:
    """Write a PNG with a top view (x-y, seen from +z) and an oblique 3D view.

    Args:
        path: output PNG.
        points: (N, 3) metres.
        groups: (N,) group ids, or give ``codes`` (N, 3) instead.
        title: figure title.
        max_points: points drawn at most (a seeded uniform subsample beyond that).
        seed: subsample seed.
        figsize, dpi: figure size in inches and resolution.
        elev, azim: oblique view angles in degrees.

    Returns:
        the path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"points must have shape (N, 3) with N > 0, got {p.shape}")
    if (groups is None) == (codes is None):
        raise ValueError("give exactly one of groups or codes")
    if codes is None:
        g = np.asarray(groups)
        if g.shape != (p.shape[0],):
            raise ValueError(f"{g.shape[0] if g.ndim else 0} groups for {p.shape[0]} points")
        codes = groups_to_codes(g)
    codes = np.asarray(codes, dtype=np.float64)
    if codes.shape != p.shape:
        raise ValueError(f"codes have shape {codes.shape}, expected {p.shape}")
    validate_codes(codes)
    g = codes_to_groups(codes)
    counts = np.bincount(g, minlength=4)

    sel = _subsample(p.shape[0], int(max_points), seed)
    ps, gs, cs = p[sel], g[sel], point_colors(codes[sel])
    size = float(np.clip(60000.0 / max(len(sel), 1), 0.8, 20.0))
    # draw order: other, wall, furniture, opening (thin openings on top); z-sorted within a group
    layers = [(np.flatnonzero(gs == k), (0.6 if k == 0 else 1.0) * size) for k in (0, 2, 1, 3)]
    layers = [(idx, s) for idx, s in layers if idx.size]

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    ax1 = fig.add_subplot(1, 2, 1)
    for idx, s in layers:
        idx = idx[np.argsort(ps[idx, 2], kind="stable")]
        ax1.scatter(ps[idx, 0], ps[idx, 1], c=cs[idx], s=s, marker="o", linewidths=0)
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.set_xlabel("x (m)")
    ax1.set_ylabel("y (m)")
    ax1.set_title("top view")

    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    for idx, s in layers:
        ax2.scatter(ps[idx, 0], ps[idx, 1], ps[idx, 2], c=cs[idx], s=s, marker="o", linewidths=0,
                    depthshade=False)
    ext = np.maximum(p.max(axis=0) - p.min(axis=0), 1e-3)
    ax2.set_box_aspect(tuple(ext))
    ax2.view_init(elev=elev, azim=azim)
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_zlabel("z (m)")
    ax2.set_title("oblique view")

    swatches = [OTHER_GREY, (1, 0, 0), (0, 1, 0), (0, 0, 1)]
    n = max(int(counts.sum()), 1)
    handles = [
        Patch(color=swatches[k], label=f"{GROUP_NAMES[k]}: {int(counts[k])} ({100.0 * counts[k] / n:.1f}%)")
        for k in (1, 2, 3, 0)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, frameon=False)
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.90, bottom=0.14, wspace=0.15)
    d = os.path.dirname(os.path.abspath(str(path)))
    os.makedirs(d, exist_ok=True)
    fig.savefig(str(path), dpi=dpi, facecolor="white")
    return str(path)


def render_preprocessed(path: PathLike, pre, title: Optional[str] = None, **kwargs) -> str:
    """Preview of what the model sees: the kept voxel points of a :class:`~.preprocess.Preprocessed`
    (shifted xyz, columns 3:6) in their voxel codes (columns 9:12)."""
    return render_preview(path, pre.point_cloud[:, 3:6], codes=pre.point_cloud[:, 9:12], title=title, **kwargs)
