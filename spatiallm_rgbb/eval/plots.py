"""PNG plots (matplotlib, Agg backend): F1 vs IoU threshold, control-strength curve, top-down scene.

Each PNG is written atomically (:mod:`spatiallm_rgbb.atomic_io`): a kill leaves the old file or the new one.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from ..atomic_io import atomic_file
from ..layout.scene import Layout
from .metrics import metric_key


def _save(fig, path: str) -> None:
    """``fig`` as a PNG at ``path``, atomically, then closed."""
    try:
        with atomic_file(path, "wb") as fh:
            fig.savefig(fh, dpi=120, format="png")
    finally:
        _pyplot().close(fig)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def f1_curves(result: dict, classes: Optional[Sequence[str]] = None) -> dict[str, tuple[list[float], list[float]]]:
    """``{class: (thresholds, f1s)}`` from an evaluate() result run with several thresholds
    (classes whose F1 is None at every threshold are left out)."""
    thresholds = sorted(result["settings"]["thresholds"])
    names = classes if classes is not None else [*result["layout_classes"], *result["box_classes"]]
    out = {}
    for name in names:
        values = [result["per_class"][name][metric_key("f1", t)] for t in thresholds]
        if any(v is not None for v in values):
            out[name] = (thresholds, [math.nan if v is None else v for v in values])
    return out


_MARKERS = "osD^v<>PXh*"


def plot_f1_vs_iou(result: dict, path: str, classes: Optional[Sequence[str]] = None, title: str = "F1 vs IoU threshold") -> str:
    """One line per class of F1 against the IoU threshold; writes ``path`` (PNG) and returns it.

    Every class has its own colour (tab20) and marker; layout classes (walls, doors, windows) are solid, boxes dashed;
    the legend sits outside the axes.
    """
    curves = f1_curves(result, classes)
    if not curves:
        raise ValueError("no class has an F1 value to plot")
    if len(result["settings"]["thresholds"]) < 2:
        raise ValueError("F1-vs-IoU needs an evaluation with at least two thresholds")
    plt = _pyplot()
    cmap = plt.get_cmap("tab20")
    fig, ax = plt.subplots(figsize=(9.5, 5))
    for i, (name, (ts, fs)) in enumerate(curves.items()):
        kind = "layout" if name in result["layout_classes"] else "box"
        ax.plot(ts, fs, "-" if kind == "layout" else "--", color=cmap(i % 20), marker=_MARKERS[i % len(_MARKERS)],
                markersize=4, linewidth=1.4, label=f"{name} ({kind})" if kind == "layout" else name)
    ax.set_xlabel("IoU threshold")
    ax.set_ylabel("F1 (mean over scenes)")
    ax.set_ylim(0, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2 if len(curves) > 12 else 1, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              title="solid: walls / doors / windows\ndashed: boxes", title_fontsize=7, frameon=False)
    fig.tight_layout()
    _save(fig, path)
    return path


def plot_control_curve(control: dict, path: str, title: str = "Target-only control strength") -> str:
    """Hit-rate, target-only success and precision (left axis) and delta-FP (right axis) against
    intensity, from an :func:`~spatiallm_rgbb.eval.controllability.evaluate_controllability` result."""
    entries = sorted(control["per_intensity"].values(), key=lambda e: e["intensity"])
    xs = [e["intensity"] for e in entries]
    nan = lambda v: math.nan if v is None else v  # noqa: E731
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ax.plot(xs, [e["hit_rate"] for e in entries], "-o", label="target hit-rate")
    ax.plot(xs, [e["success_rate"] for e in entries], "-s", label="target-only success")
    ax.plot(xs, [nan(e["precision"]) for e in entries], "-^", label="precision")
    ax.set_xlabel("injection intensity")
    ax.set_ylabel("rate")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(xs, [nan(e["delta_fp"]) for e in entries], ":d", color="gray", label="delta-FP / scene")
    ax2.set_ylabel("delta-FP per scene")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8, loc="lower right")
    ax.set_title(title)
    fig.tight_layout()
    _save(fig, path)
    return path


def _draw_layout(ax, layout: Layout, color: str, linestyle: str, label: str) -> None:
    first = True
    for w in layout.walls:
        ax.plot([w.ax, w.bx], [w.ay, w.by], color=color, linestyle=linestyle, linewidth=2,
                label=f"{label} walls" if first else None)
        first = False
    lookup = layout.wall_lookup()
    for kind, width in (("doors", 6), ("windows", 4)):
        first = True
        for o in getattr(layout, kind):
            wall = lookup.get(o.wall_id)
            if wall is None:
                continue
            c = o.corners(wall)
            ax.plot(c[:2, 0], c[:2, 1], color=color, linestyle=linestyle, linewidth=width, alpha=0.5,
                    label=f"{label} {kind}" if first else None)
            first = False
    corners = layout.box_corners()
    for i, (b, c) in enumerate(zip(layout.bboxes, corners)):
        ring = np.vstack([c[:4, :2], c[:1, :2]])
        ax.plot(ring[:, 0], ring[:, 1], color=color, linestyle=linestyle, linewidth=1,
                label=f"{label} boxes" if i == 0 else None)
        ax.text(float(b.position_x), float(b.position_y), b.class_name, color=color, fontsize=6, ha="center")


def plot_topdown(gt: Layout, pred: Layout, path: str, title: str = "") -> str:
    """Top-down drawing (x right, y up, metres) of GT (green, solid) over prediction (red, dashed):
    walls as lines, doors/windows as thick segments along their wall, boxes as rotated footprints."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    _draw_layout(ax, gt, "tab:green", "-", "GT")
    _draw_layout(ax, pred, "tab:red", "--", "pred")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    ax.set_title(title)
    fig.tight_layout()
    _save(fig, path)
    return path
