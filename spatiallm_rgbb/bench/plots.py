"""Benchmark plots: a bar chart per metric (mean ± seed std) and the control-strength curve (matplotlib, Agg)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Optional, Sequence

from .stats import LABELS


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_metric_bars(rows: Mapping[str, Mapping], metric: str, path: Path) -> Optional[str]:
    """One bar per row (mean, error bar = seed std), for one metric."""
    keys = [k for k in rows if rows[k]["metrics"][metric]["mean"] is not None]
    if not keys:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(6.0, 0.55 * len(keys) + 2), 4.2))
    means = [rows[k]["metrics"][metric]["mean"] for k in keys]
    errs = [rows[k]["metrics"][metric]["std"] or 0.0 for k in keys]
    kinds = {"floor": ("#bbbbbb", "prior floors (no input read)"), "raw": ("#888888", "raw-input baseline"),
             "control": ("#d62728", "controls"), "variant": ("#1f77b4", "RGBB variants")}
    kind_of = ["floor" if rows[k]["variant"].startswith("floor_") else
               "raw" if rows[k]["variant"] in ("raw", "utonia_raw") else
               ("control" if "@" in k else "variant") for k in keys]
    ax.bar(range(len(keys)), means, yerr=errs, color=[kinds[c][0] for c in kind_of], capsize=3)
    from matplotlib.patches import Patch

    shown = [c for c in kinds if c in kind_of]
    ax.legend(handles=[Patch(color=kinds[c][0], label=kinds[c][1]) for c in shown], fontsize=8,
              loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.set_xticks(range(len(keys)))
    ax.set_xticklabels(keys, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel(LABELS.get(metric, metric))
    top = max(m + e for m, e in zip(means, errs))
    if metric.startswith("nll_"):  # losses: zoom on the range the rows span
        low = min(m - e for m, e in zip(means, errs))
        pad = max(0.02, 0.15 * (top - low))
        ax.set_ylim(max(0.0, low - pad), top + pad)
    else:
        ax.set_ylim(0, max(1e-3, min(1.05, top * 1.15 + 0.02)))
    ax.set_title(f"{LABELS.get(metric, metric)} (mean ± seed std)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def plot_control_curve(rows: Mapping[str, Mapping], path: Path,
                       metrics: Sequence[str] = ("layout_f1@0.25", "layout_f1@0.5", "box_f1@0.25", "box_f1@0.5"),
                       losses: Sequence[str] = ("nll_wall", "nll_opening", "nll_box")) -> Optional[str]:
    """Left: F1 against code intensity (1.0 = the full model's plain evaluation); right: the teacher-forced loss
    per kind of line. The raw-input model is the dashed reference in both."""
    pts = [(1.0, "full")] + [(float(k.rsplit("_", 1)[1]), k) for k in rows if k.startswith("full@intensity_")]
    if "full" not in rows or len(pts) < 2:
        return None
    pts.sort()
    xs = [x for x, _ in pts]
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, names, ylabel in ((axes[0], metrics, "F1 (mean ± seed std)"),
                              (axes[1], losses, "held-out NLL, nats / token (lower is better)")):
        tops = [0.05]
        for m in names:
            ys = [rows[k]["metrics"][m]["mean"] for _, k in pts]
            es = [rows[k]["metrics"][m]["std"] or 0.0 for _, k in pts]
            if all(y is None for y in ys):
                continue
            ys = [math.nan if y is None else y for y in ys]
            line = ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=LABELS[m])
            tops += [y + e for y, e in zip(ys, es) if not math.isnan(y)]
            if "raw" in rows and rows["raw"]["metrics"][m]["mean"] is not None:
                ref = rows["raw"]["metrics"][m]["mean"]
                ax.axhline(ref, ls="--", lw=1, color=line[0].get_color(), alpha=0.6, label=f"{LABELS[m]}, raw-input model")
                tops.append(ref)
        if names is metrics:
            ax.set_ylim(0, min(1.05, max(tops) * 1.15))
        ax.set_xlabel("code intensity at inference (trained at 1.0)")
        ax.set_ylabel(ylabel)
        ax.set_xticks(xs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    fig.suptitle("Control strength, no retraining (dashed: raw-input model)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def plot_probe(probe: Mapping, path: Path, targets: Sequence[str] = ("door", "window", "furniture")) -> Optional[str]:
    """Probe AUC and AP per target (groups) and variant (bars, error bar = seed std)."""
    per = (probe or {}).get("targets") or {}
    variants = [v for v in ("frozen_raw", "frozen_rgbb", "frozen_random_code", "raw", "rgbb", "random_code", "rgbb_shift")
                if any(v in per.get(t, {}) for t in targets)]
    if not variants:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    width = 0.8 / len(variants)
    for ax, key in zip(axes, ("auc", "ap")):
        for i, v in enumerate(variants):
            means = [(per.get(t, {}).get(v) or {}).get(f"{key}_mean") for t in targets]
            errs = [(per.get(t, {}).get(v) or {}).get(f"{key}_std") or 0.0 for t in targets]
            xs = [j + (i - (len(variants) - 1) / 2) * width for j in range(len(targets))]
            ax.bar(xs, [math.nan if m is None else m for m in means], width, yerr=errs, capsize=2, label=v)
        ax.set_xticks(range(len(targets)))
        ax.set_xticklabels(targets)
        ax.set_ylabel(f"token probe {key.upper()} (mean ± seed std)")
        ax.set_ylim(0.5 if key == "auc" else 0.0, 1.0)
        ax.grid(axis="y", alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.suptitle("Mechanism probe: which tokens hold door / window / furniture points", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


CALIBRATION_PANELS = (("door_gap", "door-line gap (nats/token)"), ("wall_id_acc", "door wall-id accuracy"),
                      ("along_wall_err_m", "along-wall error (m)"), ("door_attention_ratio", "door attention (x uniform)"))


def plot_calibration(calibration: Mapping, path: Path) -> Optional[str]:
    """The calibration curves: one panel per reading measure, one line per arm (dashed: its baseline)."""
    arms = (calibration or {}).get("arms") or {}
    if not any(a.get("curve") for a in arms.values()):
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(CALIBRATION_PANELS), figsize=(4.0 * len(CALIBRATION_PANELS), 3.4))
    baselines = {"wall_id_acc": "wall_id_prior_acc", "along_wall_err_m": "along_wall_mean_err_m"}
    for ax, (key, title) in zip(axes, CALIBRATION_PANELS):
        for name, arm in arms.items():
            pts = [(e["step"], e[key]) for e in arm.get("curve") or [] if e.get(key) is not None]
            if pts:
                line, = ax.plot(*zip(*pts), marker="o", ms=3, label=name)
                base = [(e["step"], e[baselines[key]]) for e in arm["curve"] if e.get(baselines.get(key, "")) is not None]
                if base:
                    what = "training prior" if key == "wall_id_acc" else "mean baseline"
                    ax.plot(*zip(*base), ls="--", color=line.get_color(), alpha=0.6, label=f"{name}: {what}")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.3), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
