"""The read-out's report: ``readout.md`` (table, floors, honesty checks, command, machine, wall time) and
``readout.png`` (corrected and official F1 per class and variant, seeds as dots, the prior floors as lines)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

from .io import write_text

VARIANT_LABELS = {
    "raw": "raw (no code)",
    "rgbb_noshift": "rgbb_noshift (code columns)",
    "full": "full (code + shift)",
    "random_code": "random_code (random code + shift)",
    "floor_constant": "floor: constant answer",
    "floor_random": "floor: random training layout",
}
TABLE = (("corr_wall_f1@0.25", "Wall F1c@.25"), ("corr_wall_f1@0.5", "Wall F1c@.5"),
         ("corr_door_f1@0.25", "Door F1c@.25"), ("corr_door_f1@0.5", "Door F1c@.5"),
         ("corr_window_f1@0.25", "Win F1c@.25"), ("corr_window_f1@0.5", "Win F1c@.5"),
         ("corr_opening_miss@0.25", "Opening Missc@.25"), ("corr_layout_miss@0.25", "Layout Missc@.25"),
         ("token_auc_door", "Door-token AUC"), ("token_auc_window", "Window-token AUC"))
OFFICIAL = (("wall_f1@0.25", "Wall F1@.25"), ("wall_f1@0.5", "Wall F1@.5"), ("door_f1@0.25", "Door F1@.25"),
            ("door_f1@0.5", "Door F1@.5"), ("window_f1@0.25", "Win F1@.25"), ("window_f1@0.5", "Win F1@.5"),
            ("opening_miss@0.25", "Opening Miss@.25"), ("layout_miss@0.25", "Layout Miss@.25"))


def _cell(stats: Optional[Mapping[str, Any]]) -> str:
    if not stats or stats.get("mean") is None:
        return "–"
    if stats.get("std") is None:
        return f"{stats['mean']:.3f}"
    return f"{stats['mean']:.3f} ± {stats['std']:.3f}"


def _table(result: Mapping[str, Any], columns) -> List[str]:
    lines = ["| Row | " + " | ".join(lab for _, lab in columns) + " |",
             "|---|" + "---|" * len(columns)]
    rows = [(v, m) for v, m in result["readout"].items()] + [(v, m) for v, m in result.get("floors", {}).items()]
    for name, metrics in rows:
        n = next((s.get("n") for s in metrics.values() if s.get("n")), 0)
        lines.append(f"| {VARIANT_LABELS.get(name, name)} (n={n}) | "
                     + " | ".join(_cell(metrics.get(k)) for k, _ in columns) + " |")
    ceiling = result.get("ceiling") or {}
    lines.append("| ceiling: ground truth through the bins | "
                 + " | ".join("–" if ceiling.get(k) is None else f"{ceiling[k]:.3f}" for k, _ in columns) + " |")
    return lines


def readout_markdown(result: Mapping[str, Any]) -> str:
    cfg = result.get("config", {})
    m = result.get("machine", {})
    train_s = [v for v in (result.get("train_s") or {}).values() if v is not None]
    out = [
        "# Tier 1: the interface read-out",
        "",
        *([f"**UNFINISHED**: runs still missing: {', '.join(result['missing'])}.", ""] if result.get("missing") else []),
        "A structured set head (learned queries, attention pooling over the point tokens, Hungarian set matching: "
        "walls, and openings with class, wall id by snapping to the nearest predicted wall, along-wall position, "
        "width, height) trained jointly with the point encoder (+ the plugin) from the same seeded start per seed, "
        "no LLM. The head reads the projector's input (after the shift hook for `full` / `random_code`) and the "
        "tokens' positions. Its sets are written as SpatialLM layout text (bins), decoded like a model's answer and "
        "scored with the project's eval on the `arch` ground truth (walls, doors, windows). Scenes: `reading` preset "
        "with invisible openings (doors and windows are flush with the wall: only the code tells them apart).",
        "",
        f"- runs: {len(cfg.get('readout_variants', []))} variants x seeds {list(cfg.get('readout_seeds', []))}, "
        f"{cfg.get('readout_steps')} steps each, one scene per step, lr {cfg.get('readout_learning_rate')} "
        f"(encoder and head; the plugin in its own group: lrs per group {result.get('lr_groups')}), "
        f"augmentation {'on (quarter turns about z, translation up to 1 m)' if cfg.get('readout_augment') else 'off'}",
        f"- scenes: {result.get('num_train_scenes')} train / {result.get('num_test_scenes')} test; "
        f"point encoder overrides {cfg.get('point_overrides')}; num_bins {cfg.get('num_bins')}",
        f"- device: {result.get('device')}; machine: {m.get('cpu')} ({m.get('cpu_count')} cores, shared), torch "
        f"{m.get('torch')}; {cfg.get('jobs')} worker process(es) x {cfg.get('threads')} thread(s)",
        f"- wall time of this invocation: {result.get('wall_time_s', 0):.0f} s; training time per run "
        + (f"{min(train_s):.0f}-{max(train_s):.0f} s (sum {sum(train_s):.0f} s)" if train_s else "–"),
        f"- command: `{result.get('command')}` (code at commit {result.get('git_commit')})",
        "",
        "## Corrected protocol (unsigned plane distance; the official test matches a parallel wall at any distance)",
        "",
        "Mean ± sample std over seeds (n = seeds). F1 per class averaged over the scenes with a prediction or a "
        "ground truth of that class; Miss@.25: share of ground-truth elements unmatched at IoU 0.25. Token AUC: the "
        "head's own per-token door / window classifier on the held-out tokens (the probe's measure, here trained "
        "with the set head).",
        "",
        *_table(result, TABLE),
        "",
        "## Official protocol",
        "",
        *_table(result, OFFICIAL),
        "",
        "## Honesty checks",
        "",
        "A difference counts only beyond 2x the pooled seed standard deviation of the two rows.",
        "",
        "| Comparison | Metric | a − b | 2 x pooled std | Verdict |",
        "|---|---|---|---|---|",
    ]
    for c in result.get("honesty", []):
        spread = "–" if c.get("spread") is None else f"{2 * c['spread']:.3f}"
        out.append(f"| {c['a']} vs {c['b']} ({c['what']}) | {c['metric']} | {c['diff']:+.3f} | {spread} | "
                   f"{c['verdict']} |")
    usage = result.get("code_usage") or {}
    norms = {k: v["code_stem_norm"] for k, v in usage.items() if v}
    if norms:
        out += ["", "## Code usage", "", "Norm of the stem's code columns at the end of each run: "
                + ", ".join(f"{k} {v:.3f}" for k, v in sorted(norms.items())) + "."]
    out += ["", "Plot: `readout.png`. Numbers: `readout.json` (`readout` {variant: {metric: {mean, std, seeds, "
            "values}}}, `floors`, `ceiling`, `honesty`, `curves`).", ""]
    return "\n".join(out)


def readout_plot(result: Mapping[str, Any], path: Path) -> Optional[Path]:
    """Bars (mean, seed std) of F1@.25 per class, corrected and official, per variant; seeds as dots; the floors
    as dashed lines; legend outside the axes."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    import numpy as np

    variants = list(result["readout"])
    classes = ("wall", "door", "window")
    colors = {"raw": "#7f7f7f", "rgbb_noshift": "#1f77b4", "full": "#d62728", "random_code": "#ff7f0e"}
    floor_style = {"floor_constant": ("black", "--"), "floor_random": ("#2ca02c", ":")}
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), gridspec_kw={"width_ratios": [3, 3, 2]})
    width = 0.8 / max(1, len(variants))
    panels = ((axes[0], "corr_{}_f1@0.25", classes, "corrected protocol", "{} F1@.25"),
              (axes[1], "{}_f1@0.25", classes, "official protocol", "{} F1@.25"),
              (axes[2], "token_auc_{}", ("door", "window"), "head's token classifier (held-out)", "{}-token AUC"))
    for ax, key, classes, title, tick in panels:
        for i, v in enumerate(variants):
            means, stds = [], []
            for j, c in enumerate(classes):
                s = result["readout"][v].get(key.format(c), {})
                means.append(s.get("mean") or 0.0)
                stds.append(s.get("std") or 0.0)
                x = j + (i - (len(variants) - 1) / 2) * width
                vals = [y for y in s.get("values", []) if y is not None]
                ax.scatter([x] * len(vals), vals, s=10, color="black", zorder=3)
            xs = np.arange(len(classes)) + (i - (len(variants) - 1) / 2) * width
            ax.bar(xs, means, width * 0.95, yerr=stds, capsize=2, color=colors.get(v, None),
                   label=VARIANT_LABELS.get(v, v))
        for name, metrics in (result.get("floors") or {}).items():
            color, ls = floor_style.get(name, ("gray", "-."))
            for j, c in enumerate(classes):
                s = metrics.get(key.format(c), {})
                if s.get("mean") is not None:
                    ax.hlines(s["mean"], j - 0.45, j + 0.45, colors=color, linestyles=ls,
                              label=VARIANT_LABELS.get(name, name) if j == 0 else None)
        ax.set_xticks(range(len(classes)))
        ax.set_xticklabels([tick.format(c) for c in classes])
        ax.set_title(title, fontsize=10)
        ax.set_ylim(0, 1.05)
        ax.grid(axis="y", alpha=0.3)
    axes[2].axhline(0.5, color="gray", lw=0.8, ls="-.", label="chance (AUC 0.5)")
    axes[0].set_ylabel("mean ± seed std; dots: seeds")
    handles, labels = axes[0].get_legend_handles_labels()
    h2, l2 = axes[2].get_legend_handles_labels()
    handles += [h for h, lab in zip(h2, l2) if lab.startswith("chance")]
    labels += [lab for lab in l2 if lab.startswith("chance")]
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(0.82, 0.5), fontsize=8, frameon=False)
    fig.suptitle("Tier 1 read-out: layout F1 and token AUC of a set head on the point tokens (reading scenes, "
                 "invisible openings)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.82, 0.95))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_readout_report(result: Mapping[str, Any], out_dir: Path) -> Dict[str, Optional[str]]:
    md = write_text(Path(out_dir) / "readout.md", readout_markdown(result))
    png = readout_plot(result, Path(out_dir) / "readout.png")
    return {"markdown": str(md), "plot": str(png) if png else None}
