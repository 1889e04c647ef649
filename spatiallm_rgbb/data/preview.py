"""PNG preview of an RGBB-coloured cloud: a top view and an oblique view side by side.

Points are drawn in their code colour (furniture red, wall green, opening blue, scaled by the code
intensity); black (other) points are drawn dark grey so they show on the white background. Draw
order is other (smaller), wall, furniture, opening, so thin openings stay visible on top. A legend gives each group's point count.
An optional layout is drawn over both views in the same (input) frame: walls as their centre
segments (top view) and outline quads (oblique view) in dark green, doors / windows as rectangles on
their walls in blue, boxes as oriented outlines in dark red with their class name in the top view.
Rendering uses matplotlib's Agg canvas directly (no global backend switch, no display needed).
"""

from __future__ import annotations

import os
from typing import Optional, Tuple, Union

import numpy as np

from ..codes import GROUP_NAMES, codes_to_groups, groups_to_codes, validate_codes
from ..layout import Layout

WALL_LINE = (0.0, 0.4, 0.0)
OPENING_LINE = (0.0, 0.2, 0.9)
BOX_LINE = (0.6, 0.0, 0.0)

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
    layout: Optional[Layout] = None,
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
        layout: optional layout in metres, in the points' frame, drawn over both views.

    Returns:
        the path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"points must have shape (N, 3) with N > 0, got {p.shape}")
    codes = _preview_codes(p, groups, codes)
    g = codes_to_groups(codes)

    sel = _subsample(p.shape[0], int(max_points), seed)
    ps, gs, cs = p[sel], g[sel], point_colors(codes[sel])
    size = float(np.clip(60000.0 / max(len(sel), 1), 0.8, 20.0))
    # draw order: other, wall, furniture, opening (thin openings on top); z-sorted within a group
    layers = [(np.flatnonzero(gs == k), (0.6 if k == 0 else 1.0) * size) for k in (0, 2, 1, 3)]
    layers = [(idx, s) for idx, s in layers if idx.size]

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    ax1 = fig.add_subplot(1, 2, 1)
    _top_view(ax1, ps, cs, layers)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    _oblique_view(ax2, ps, cs, layers, np.maximum(p.max(axis=0) - p.min(axis=0), 1e-3), elev, azim)
    if layout is not None:
        draw_layout(ax1, ax2, layout)
    _group_legend(fig, np.bincount(g, minlength=4))
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.06, right=0.94, top=0.90, bottom=0.14, wspace=0.15)
    d = os.path.dirname(os.path.abspath(str(path)))
    os.makedirs(d, exist_ok=True)
    fig.savefig(str(path), dpi=dpi, facecolor="white")
    return str(path)


def _preview_codes(p: np.ndarray, groups: Optional[np.ndarray], codes: Optional[np.ndarray]) -> np.ndarray:
    """(N, 3) validated codes from exactly one of ``groups`` / ``codes``."""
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
    return codes


def _top_view(ax, ps: np.ndarray, cs: np.ndarray, layers: list) -> None:
    for idx, s in layers:
        idx = idx[np.argsort(ps[idx, 2], kind="stable")]
        ax.scatter(ps[idx, 0], ps[idx, 1], c=cs[idx], s=s, marker="o", linewidths=0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("top view")


def _oblique_view(ax, ps: np.ndarray, cs: np.ndarray, layers: list, extent: np.ndarray, elev: float,
                  azim: float) -> None:
    for idx, s in layers:
        ax.scatter(ps[idx, 0], ps[idx, 1], ps[idx, 2], c=cs[idx], s=s, marker="o", linewidths=0, depthshade=False)
    ax.set_box_aspect(tuple(extent))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)", labelpad=2)
    ax.set_title("oblique view")


def _group_legend(fig, counts: np.ndarray) -> None:
    """One swatch per group with its point count and share, below the views."""
    from matplotlib.patches import Patch

    swatches = [OTHER_GREY, (1, 0, 0), (0, 1, 0), (0, 0, 1)]
    n = max(int(counts.sum()), 1)
    handles = [
        Patch(color=swatches[k], label=f"{GROUP_NAMES[k]}: {int(counts[k])} ({100.0 * counts[k] / n:.1f}%)")
        for k in (1, 2, 3, 0)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, frameon=False)


def _opening_quad(o, wall) -> Optional[np.ndarray]:
    """(4, 3) corners of a door / window rectangle in its wall's plane, None for a zero-length wall."""
    a = np.array([float(wall.ax), float(wall.ay)])
    d = np.array([float(wall.bx), float(wall.by)]) - a
    length = float(np.hypot(*d))
    if length < 1e-9:
        return None
    u = d / length
    c = np.asarray(o.center, dtype=float)
    hw, hh = abs(float(o.width)) / 2, abs(float(o.height)) / 2
    return np.array([[*(c[:2] + su * hw * u), c[2] + sz * hh] for su, sz in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def draw_layout(ax_top, ax_3d, layout: Layout) -> None:
    """Draw a metric layout over a top-view axes and a 3D axes (same frame as the points)."""
    for w in layout.walls:
        ax_top.plot([w.ax, w.bx], [w.ay, w.by], color=WALL_LINE, lw=1.5)
        q = np.array([[w.ax, w.ay, w.az], [w.bx, w.by, w.bz], [w.bx, w.by, w.bz + abs(w.height)],
                      [w.ax, w.ay, w.az + abs(w.height)], [w.ax, w.ay, w.az]], dtype=float)
        ax_3d.plot(q[:, 0], q[:, 1], q[:, 2], color=WALL_LINE, lw=0.8)
    walls = layout.wall_lookup()
    for o in layout.doors + layout.windows:
        w = walls.get(o.wall_id)
        q = None if w is None else _opening_quad(o, w)
        if q is None:
            continue
        ax_top.plot(q[:2, 0], q[:2, 1], color=OPENING_LINE, lw=3.0)
        q = np.vstack([q, q[:1]])
        ax_3d.plot(q[:, 0], q[:, 1], q[:, 2], color=OPENING_LINE, lw=1.2)
    for b in layout.bboxes:
        k = b.corners()
        ring = [0, 1, 2, 3, 0]
        ax_top.plot(k[ring, 0], k[ring, 1], color=BOX_LINE, lw=0.9)
        ax_top.text(float(b.center[0]), float(b.center[1]), b.class_name, fontsize=6, color=BOX_LINE,
                    ha="center", va="center")
        for loop in ([0, 1, 2, 3, 0], [4, 5, 6, 7, 4]):
            ax_3d.plot(k[loop, 0], k[loop, 1], k[loop, 2], color=BOX_LINE, lw=0.6)
        for i in range(4):
            ax_3d.plot(k[[i, i + 4], 0], k[[i, i + 4], 1], k[[i, i + 4], 2], color=BOX_LINE, lw=0.6)


def render_preprocessed(path: PathLike, pre, title: Optional[str] = None, layout: Optional[Layout] = None,
                        **kwargs) -> str:
    """Preview of what the model sees: the kept voxel points of a :class:`~.preprocess.Preprocessed`
    in their voxel codes (columns 9:12), moved back to the input frame (shifted xyz + ``pre.offset``),
    with an optional ``layout`` in the input frame drawn over them."""
    xyz = pre.point_cloud[:, 3:6].astype(np.float64) + np.asarray(pre.offset, dtype=np.float64)[None, :]
    return render_preview(path, xyz, codes=pre.point_cloud[:, 9:12], title=title, layout=layout, **kwargs)
