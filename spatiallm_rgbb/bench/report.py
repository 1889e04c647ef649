"""Benchmark report: ``results.json``, ``results.md`` and PNGs (a bar chart per metric, the control-strength curve).

Rows are (variant, condition): a trained variant's plain evaluation (``base``) or one of its inference-only
controls. Every metric is reported as mean and sample standard deviation (ddof 1) over the seeds the row was run
with, and the number of seeds. The "Honesty" section compares the pairs the paper's claims rest on: a difference
counts as *beyond seed spread* only when it exceeds twice the pooled seed standard deviation of the two rows; for
single-seed rows the spread of the headline ``full`` row stands in (and the text says so).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .metrics import HEADLINE_METRICS, LOWER_IS_BETTER, METRICS, NLL_METRICS, READING_METRICS, SLICE_METRICS
from .variants import VARIANTS, default_controls

ALL_METRICS = METRICS + SLICE_METRICS + NLL_METRICS + READING_METRICS + (("valid_line_rate", "Valid lines"),)
LABELS = dict(ALL_METRICS)
VARIANT_LABELS = {v.name: v.label for v in VARIANTS}
COMPARISONS: Tuple[Tuple[str, str, str], ...] = (
    ("full", "raw", "full interface vs raw input"),
    ("rgbb_noshift", "raw", "RGBB input (no shift) vs raw input"),
    ("full", "rgbb_noshift", "routed shift on top of RGBB input"),
    ("full", "random_code", "semantic code vs random four-colour code"),
    ("full", "naive_fusion", "shared point-level interface vs naive post-encoder fusion"),
    ("full", "no_ratio", "ratio term"),
    ("full", "no_budget", "budget term"),
    ("full", "no_entropy", "entropy term"),
    ("full@perturb", "full", "colour perturbation at inference (expected: lower)"),
    ("utonia_full", "utonia_raw", "Utonia-like: full vs raw"),
)


# ============================================================================================== aggregation
def _stats(values: Sequence[Optional[float]]) -> Dict[str, Any]:
    vals = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return {"mean": None, "std": None, "n": 0, "values": []}
    std = float(np.std(vals, ddof=1)) if len(vals) > 1 else None
    return {"mean": float(np.mean(vals)), "std": std, "n": len(vals), "values": vals}


def row_key(variant: str, condition: str) -> str:
    return variant if condition == "base" else f"{variant}@{condition}"


def aggregate(bench: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """``{row key: {"variant", "condition", "label", "seeds", "metrics": {key: stats}, "train_time_s",
    "latency_s", "prefill_s", "trainable", "plugin_params", "final_loss"}}`` over the finished tasks."""
    grouped: Dict[str, List[Tuple[Mapping, Mapping]]] = {}
    for task in bench["tasks"]:
        if task.get("status") != "ok":
            continue
        for cond, entry in task["conditions"].items():
            grouped.setdefault(row_key(task["variant"], cond), []).append((task, entry))
    controls = {c.name: c.label for c in default_controls(bench["config"].get("perturb_fraction", 0.3),
                                                          bench["config"].get("intensities", (0.75, 0.5, 0.25)))}
    order = {v.name: i for i, v in enumerate(VARIANTS)}
    grouped = dict(sorted(grouped.items(), key=lambda kv: (order.get(kv[1][0][0]["variant"], len(order)),
                                                          "@" in kv[0], kv[0])))
    rows: Dict[str, Dict[str, Any]] = {}
    for key, items in grouped.items():
        task0, entry0 = items[0]
        variant = task0["variant"]
        cond = key.split("@", 1)[1] if "@" in key else "base"
        label = VARIANT_LABELS.get(variant, variant)
        if cond != "base":
            label = f"{label}: {(entry0.get('control') or {}).get('label') or controls.get(cond, cond)}"
        metrics = {m: _stats([e["metrics"].get(m) for _, e in items]) for m, _ in ALL_METRICS}
        rows[key] = {
            "variant": variant,
            "condition": cond,
            "label": label,
            "seeds": [t["seed"] for t, _ in items],
            "metrics": metrics,
            "per_seed": {m: {int(t["seed"]): e["metrics"].get(m) for t, e in items} for m, _ in ALL_METRICS},
            "train_time_s": _stats([t["train"]["train_time_s"] for t, _ in items]),
            "final_loss": _stats([t["train"]["final_loss"] for t, _ in items]),
            "latency_s": _stats([e["generation"]["latency_s"] for _, e in items]),
            "prefill_s": _stats([e["generation"].get("prefill_s") for _, e in items]),
            "new_tokens": _stats([e["generation"]["new_tokens_mean"] for _, e in items]),
            "truncated": int(sum(e["generation"]["truncated"] for _, e in items)),
            "trainable": int(task0["parameters"]["trainable"]),
            "plugin_params": int(task0["parameters"].get("plugin", 0)),
        }
    return rows


def compare(rows: Mapping[str, Mapping], a: str, b: str, metric: str) -> Optional[Dict[str, Any]]:
    """Difference of means ``a - b`` for one metric and whether it exceeds the seed spread (module docstring)."""
    if a not in rows or b not in rows:
        return None
    ma, mb = rows[a]["metrics"][metric], rows[b]["metrics"][metric]
    if a.startswith(b + "@") and set(rows[a]["seeds"]) != set(rows[b]["seeds"]):
        # an inference-only control runs on some seeds of its model: compare with the same seeds' plain evaluation
        per_seed = rows[b].get("per_seed", {}).get(metric, {})
        mb = _stats([per_seed.get(int(s)) for s in rows[a]["seeds"]])
    if ma["mean"] is None or mb["mean"] is None:
        return None
    sds = [s for s in (ma["std"], mb["std"]) if s is not None]
    proxy = False
    if not sds and "full" in rows and rows["full"]["metrics"][metric]["std"] is not None:
        sds = [rows["full"]["metrics"][metric]["std"]]
        proxy = True
    spread = float(math.sqrt(np.mean(np.square(sds)))) if sds else None
    diff = ma["mean"] - mb["mean"]
    if spread is None:
        verdict = "no seed spread available (single seed)"
    elif abs(diff) > 2 * spread:
        verdict = "beyond seed spread"
    else:
        verdict = "within seed spread"
    return {"a": a, "b": b, "metric": metric, "diff": diff, "spread": spread, "spread_from_full": proxy,
            "n_a": ma["n"], "n_b": mb["n"], "verdict": verdict}


def code_sensitivity(rows: Mapping[str, Mapping]) -> Optional[Dict[str, Any]]:
    """How much the trained ``full`` models react to their code at inference: the largest change of a teacher-forced
    loss (``nll_*``) and of any F1 between the plain evaluation and each control, paired per seed (the same
    trained model). Near zero means the models do not use the code."""
    if "full" not in rows:
        return None
    ctrl = [k for k in rows if k.startswith("full@")]
    if not ctrl:
        return None
    nll = [m for m, _ in NLL_METRICS]
    f1 = [m for m, _ in METRICS if "f1" in m]
    out: Dict[str, Any] = {"controls": ctrl}
    base = rows["full"].get("per_seed", {})
    for name, keys in (("max_abs_delta_nll", nll), ("max_abs_delta_f1", f1)):
        deltas = []
        for k in ctrl:
            for m in keys:
                for seed, value in rows[k].get("per_seed", {}).get(m, {}).items():
                    plain = base.get(m, {}).get(seed)
                    if value is not None and plain is not None:  # the same trained model, with and without
                        deltas.append(abs(value - plain))
        out[name] = max(deltas) if deltas else None
    return out


def honesty(rows: Mapping[str, Mapping]) -> List[Dict[str, Any]]:
    out = []
    for a, b, what in COMPARISONS:
        for m in HEADLINE_METRICS:
            c = compare(rows, a, b, m)
            if c is not None:
                c["what"] = what
                out.append(c)
    return out


# ============================================================================================== markdown
def _cell(stats: Mapping[str, Any], digits: int = 3) -> str:
    if stats["mean"] is None:
        return "-"
    s = f"{stats['mean']:.{digits}f}"
    if stats["std"] is not None:
        s += f" ± {stats['std']:.{digits}f}"
    return s


def _table(rows: Mapping[str, Mapping], keys: Sequence[str], metrics: Sequence[Tuple[str, str]]) -> List[str]:
    keys = [k for k in keys if k in rows]
    if not keys:
        return []
    lines = ["| Variant | seeds | " + " | ".join(lbl for _, lbl in metrics) + " |",
             "|---|---|" + "---|" * len(metrics)]
    for k in keys:
        r = rows[k]
        lines.append(f"| {r['label']} | {len(r['seeds'])} | " + " | ".join(_cell(r["metrics"][m]) for m, _ in metrics) + " |")
    return lines


def _seconds(stats: Mapping[str, Any], digits: int = 1) -> str:
    if stats["mean"] is None:
        return "-"
    s = f"{stats['mean']:.{digits}f}"
    return s + (f" ± {stats['std']:.{digits}f}" if stats["std"] is not None else "")


def render_markdown(bench: Mapping[str, Any], rows: Mapping[str, Mapping], checks: List[Dict[str, Any]],
                    plots: Mapping[str, str], command: Optional[str] = None) -> str:
    cfg = bench["config"]
    m = bench["machine"]
    lines = [f"# RGBB synthetic ablation benchmark ({cfg.get('preset', 'custom')} run)", ""]
    if cfg.get("preset") == "quick":
        lines += ["> **Smoke run** (`--quick`): a few scenes, a few training steps, one seed. These numbers only show",
                  "> that every variant trains, decodes and is evaluated end to end; they say nothing about the method.", ""]
    if command:
        lines += ["Command:", "", "```", command, "```", ""]
    lines += [
        f"Machine: {m['cpu']} ({m['cpu_count']} CPUs), {m['platform']}; Python {m['python']}, torch {m['torch']}, "
        f"transformers {m['transformers']}, numpy {m['numpy']}. "
        f"{cfg['jobs']} worker process(es) x {cfg['threads']} torch thread(s). Wall time of this invocation: "
        f"{bench['wall_time_s'] / 60:.1f} min.",
        "",
        f"Data: `spatiallm_rgbb.synth` `{cfg['scene_preset']}` scenes (dataset seed {cfg['data_seed']}), "
        f"{bench['num_train_scenes']} train / {bench['num_test_scenes']} test scenes; oracle RGBB from the per-point "
        f"labels. Host: reference tiny host (Qwen2 decoder + Sonata-like encoder), LLM overrides "
        f"`{cfg['llm_overrides']}`, num_bins {cfg['num_bins']} (grid and layout bins {32 / cfg['num_bins']:.3f} m). "
        + (f"Pretraining (stand-in for a released checkpoint): the raw-input host of each encoder trained "
           f"{cfg['pretrain_steps']} steps (lr {cfg['pretrain_learning_rate']:g}, seed {cfg['pretrain_seed']}) once; every "
           "variant of that encoder starts from it and then trains as below. "
           if cfg.get("pretrain_steps") else "No pretraining: every variant trains its host from random weights. ")
        + f"Training: stock `transformers.Trainer`, {cfg['steps']} steps x batch {cfg['batch_size']}, AdamW lr "
        f"{cfg['learning_rate']:g} cosine, warmup {cfg['warmup_steps']}, identical for every variant; seeds "
        f"{list(cfg['seeds'])} (multi-seed rows) / {cfg['seeds'][0]} (single-seed rows). Decoding: greedy, one scene "
        f"per `generate` call. Plugin config: package defaults `RGBBConfig()` plus `{cfg['base_rgbb'] or {}}` for every "
        f"wrapped variant, only the listed term switched off in the ablations. Cells: mean ± sample std over seeds.",
        "",
    ]
    ref = bench.get("reference", {}).get("gt_quantized")
    if ref:
        lines += [f"Ceiling: the ground truth after the shift + discretization round trip scores layout F1@.25 "
                  f"{_f(ref['layout_f1@0.25'])} / @.5 {_f(ref['layout_f1@0.5'])}, box F1@.25 {_f(ref['box_f1@0.25'])} / "
                  f"@.5 {_f(ref['box_f1@0.5'])} at num_bins {cfg['num_bins']}.", ""]

    head = ["raw", "rgbb_noshift", "full", "random_code"]
    lines += ["## Headline: layout and box F1, miss rate", ""] + _table(rows, head, METRICS) + [""]
    lines += ["## Component ablations (paper Table 4)", "",
              "+: no retraining (inference-time input edit on the trained full model).", ""]
    lines += _table(rows, ["full", "no_ratio", "no_budget", "no_entropy", "full@perturb"], METRICS) + [""]
    lines += ["## Controlled interface diagnostics (paper Table 5)", ""]
    lines += _table(rows, ["full", "random_code", "naive_fusion", "rgbb_noshift"], METRICS) + [""]
    ctrl = ["raw", "full"] + sorted([k for k in rows if k.startswith("full@intensity_")],
                                    key=lambda k: -float(k.rsplit("_", 1)[1]))
    lines += ["## Control strength: code intensity at inference (no retraining)", "",
              "The point-input reference is the raw-input model. The controls run on the first seed's trained `full` "
              "model (`control_seeds`); the Honesty section compares each with that seed's plain evaluation.", ""]
    lines += _table(rows, ctrl, METRICS[6:]) + [""]
    if plots.get("control_curve"):
        lines += [f"![control-strength curve]({plots['control_curve']})", ""]
    lines += ["## Failure slices", "", "Thin openings: GT doors/windows of width <= Q1; cluttered: scenes with "
              "furniture count >= Q3; low support: scenes with point count <= Q1 (test split, ties included).", ""]
    order = [v.name for v in VARIANTS] + [k for k in rows if "@" in k]
    lines += _table(rows, [k for k in order if k in rows], SLICE_METRICS + (("valid_line_rate", "Valid lines"),)) + [""]
    lines += ["## Teacher-forced held-out loss (diagnostic)", "",
              "Next-token loss (nats / token, lower is better) of the ground-truth test answers, per kind of layout "
              "line: low-variance evidence of whether an input makes the right layout more likely, also where greedy "
              "decoding does not yet reach the IoU thresholds. Not a paper metric.", ""]
    lines += _table(rows, [k for k in order if k in rows], NLL_METRICS) + [""]
    lines += reading_section(bench, rows, [k for k in order if k in rows and "@" not in k])
    lines += ["## Backbone swap (Utonia-like encoder, installed with `swap_backbone` before training)", ""]
    lines += _table(rows, ["raw", "full", "utonia_raw", "utonia_full"], METRICS[6:] + NLL_METRICS[1:3]) + [""]
    lines += ["## Efficiency", "",
              "| Variant | trainable params | plugin / fusion params | train time (s) | final train loss | "
              "latency (s / scene) | prefill (s) | new tokens | encoder forwards |", "|---|---|---|---|---|---|---|---|---|"]
    fwds = {"raw": "1", "utonia_raw": "1", "rgbb_noshift": "1", "naive_fusion": "1 + 1 (semantic encoder)"}
    for v in VARIANTS:
        if v.name not in rows:
            continue
        r = rows[v.name]
        lines.append(
            f"| {r['label']} | {r['trainable']:,} | {r['plugin_params']:,} | {_seconds(r['train_time_s'], 0)} | "
            f"{_cell(r['final_loss'])} | {_seconds(r['latency_s'], 2)} | {_seconds(r['prefill_s'], 3)} | "
            f"{_seconds(r['new_tokens'], 0)} | {fwds.get(v.name, 'K+1 = 4')} |"
        )
    lines += [""]
    lines += ["## Honesty: which differences exceed the seed spread", "",
              "A difference of means counts as beyond seed spread when |diff| > 2 x pooled seed std of the two rows. "
              "Single-seed rows borrow the std of the `full` row (marked *). With 3 seeds this is a rough screen, "
              "not a significance test.", ""]
    if checks:
        metrics = [m for m in HEADLINE_METRICS if any(c["metric"] == m for c in checks)]
        lines += ["Cells: difference of means a - b (pooled seed std); **bold** = beyond seed spread.", "",
                  "| comparison | " + " | ".join(LABELS.get(m, m) for m in metrics) + " |",
                  "|---|" + "---|" * len(metrics)]
        by_pair: Dict[Tuple[str, str], Dict[str, Dict[str, Any]]] = {}
        for c in checks:
            by_pair.setdefault((c["a"], c["b"]), {})[c["metric"]] = c
        for (a, b), cs in by_pair.items():
            what = next(iter(cs.values()))["what"]
            cells = []
            for m in metrics:
                c = cs.get(m)
                if c is None:
                    cells.append("-")
                    continue
                sp = "-" if c["spread"] is None else f"{c['spread']:.3f}{'*' if c['spread_from_full'] else ''}"
                d = f"{c['diff']:+.3f}"
                cells.append(f"**{d}** ({sp})" if c["verdict"] == "beyond seed spread" else f"{d} ({sp})")
            lines.append(f"| {what} (`{a}` - `{b}`) | " + " | ".join(cells) + " |")
        lines += [""] + summary_sentences(checks) + [""]
    sens = code_sensitivity(rows)
    if sens and sens["max_abs_delta_nll"] is not None:
        dn, df = sens["max_abs_delta_nll"], sens["max_abs_delta_f1"]
        verdict = ("the trained full models barely react to their code: at this scale they did not learn to use the "
                   "semantic input, so no difference between the code variants can be attributed to semantics"
                   if dn < 0.005 else "the trained full models do react to their code")
        lines += [f"- Code sensitivity (inference-only controls on `full`): largest change of a held-out loss "
                  f"{dn:.2g} nats / token, of an F1 {'-' if df is None else f'{df:.2g}'}; {verdict}.", ""]
    if plots.get("bars"):
        lines += ["## Plots", ""] + [f"- [{LABELS.get(k, k)}]({p})" for k, p in plots["bars"].items()] + [""]
    failed = [t for t in bench["tasks"] if t.get("status") != "ok"]
    if failed:
        lines += ["## Failed tasks", ""] + [f"- {t['variant']} seed {t['seed']}: {t.get('error')}" for t in failed] + [""]
    return "\n".join(lines)


def reading_section(bench: Mapping[str, Any], rows: Mapping[str, Mapping], keys: Sequence[str]) -> List[str]:
    """Do the models read their point tokens? The held-out loss with each scene's own points against the loss
    with another test scene's points (same prompt and answer). A gap near zero means the answers come from the
    language prior alone, and no input variant can then make a difference."""
    lines = ["## Do the models read their point tokens? (diagnostic)", "",
             "Held-out loss (nats / token) with each test scene's own point cloud, and with the next test scene's "
             "point cloud in its place (same prompt and answer). Gap = other - own: how much the answers depend on "
             "the points at all; near zero means the model answers from the language prior.", "",
             "| Model | seeds | NLL all, own points | other scene's points | gap all | gap wall | gap door/window | gap box |",
             "|---|---|---|---|---|---|---|---|"]
    for backbone, res in (bench.get("pretrained") or {}).items():
        if res.get("status") != "ok":
            continue
        own, other = res["held_out"], res["held_out_other_scene_points"]
        gaps = [None if own.get(k) is None or other.get(k) is None else other[k] - own[k]
                for k in ("nll_all", "nll_wall", "nll_opening", "nll_box")]
        lines.append(f"| pretrained {backbone} host ({res['train']['steps']} raw steps) | 1 | {_f(own['nll_all'])} | "
                     f"{_f(other['nll_all'])} | " + " | ".join("-" if g is None else f"{g:+.4f}" for g in gaps) + " |")
    for k in keys:
        r = rows[k]
        m = r["metrics"]
        if m.get("nll_all_other_scene", {}).get("mean") is None:
            continue
        gaps = []
        per_seed = r.get("per_seed", {})
        for kind in ("all", "wall", "opening", "box"):  # paired per seed, like the controls in compare()
            own, other = per_seed.get(f"nll_{kind}", {}), per_seed.get(f"nll_{kind}_other_scene", {})
            diffs = [other[s] - own[s] for s in own if own[s] is not None and other.get(s) is not None]
            gaps.append(float(np.mean(diffs)) if diffs else None)
        lines.append(f"| {r['label']} | {len(r['seeds'])} | {_f(m['nll_all']['mean'])} | "
                     f"{_f(m['nll_all_other_scene']['mean'])} | "
                     + " | ".join("-" if g is None else f"{g:+.4f}" for g in gaps) + " |")
    return lines + [""]


def summary_sentences(checks: List[Dict[str, Any]]) -> List[str]:
    """Plain sentences: per comparison, how many headline metrics moved beyond the seed spread, and which way."""
    out = []
    by: Dict[Tuple[str, str], List[Dict[str, Any]]] = {}
    for c in checks:
        by.setdefault((c["a"], c["b"]), []).append(c)
    for (a, b), cs in by.items():
        beyond = [c for c in cs if c["verdict"] == "beyond seed spread"]
        if all(c["spread"] is None for c in cs):
            out.append(f"- `{a}` vs `{b}` ({cs[0]['what']}): single seed on both sides, no seed spread to compare "
                       "with; no conclusion.")
            continue
        if not beyond:
            out.append(f"- `{a}` vs `{b}` ({cs[0]['what']}): every headline difference is within the seed spread; "
                       "this benchmark does not resolve it.")
            continue
        better = [c for c in beyond if (c["diff"] < 0) == (c["metric"] in LOWER_IS_BETTER)]
        worse = [c for c in beyond if c not in better]
        parts = []
        if better:
            parts.append("`a` better on " + ", ".join(LABELS[c["metric"]] for c in better))
        if worse:
            parts.append("`a` worse on " + ", ".join(LABELS[c["metric"]] for c in worse))
        out.append(f"- `{a}` vs `{b}` ({cs[0]['what']}): beyond seed spread: {'; '.join(parts)}; the other "
                   f"{len(cs) - len(beyond)} headline metric(s) within spread.")
    return out


def _f(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


# ============================================================================================== plots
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
    colors = ["#888888" if rows[k]["variant"] in ("raw", "utonia_raw") else
              ("#d62728" if "@" in k else "#1f77b4") for k in keys]
    ax.bar(range(len(keys)), means, yerr=errs, color=colors, capsize=3)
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
    ax.set_title(f"{LABELS.get(metric, metric)} (mean ± seed std; grey raw, red inference-only controls)", fontsize=9)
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
                ax.axhline(ref, ls="--", lw=1, color=line[0].get_color(), alpha=0.6)
                tops.append(ref)
        if names is metrics:
            ax.set_ylim(0, min(1.05, max(tops) * 1.15))
        ax.set_xlabel("code intensity at inference (trained at 1.0)")
        ax.set_ylabel(ylabel)
        ax.set_xticks(xs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Control strength, no retraining (dashed: raw-input model)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


# ============================================================================================== entry
def write_report(bench: Mapping[str, Any], out_dir, command: Optional[str] = None) -> Dict[str, str]:
    """Write ``results.json``, ``results.md`` and ``plots/*.png`` under ``out_dir``; returns their paths."""
    from .run import write_json

    out = Path(out_dir)
    plots_dir = out / "plots"
    plots_dir.mkdir(parents=True, exist_ok=True)
    rows = aggregate(bench)
    checks = honesty(rows)
    bars = {}
    for m, _ in ALL_METRICS:
        p = plot_metric_bars(rows, m, plots_dir / f"{m.replace('@', '_at_')}.png")
        if p:
            bars[m] = str(Path(p).relative_to(out))
    curve = plot_control_curve(rows, plots_dir / "control_strength.png")
    plots = {"bars": bars, "control_curve": str(Path(curve).relative_to(out)) if curve else None}
    if command is None:
        command = bench.get("command")
    md = render_markdown(bench, rows, checks, plots, command)
    (out / "results.md").write_text(md + "\n", encoding="utf-8")
    payload = {k: v for k, v in bench.items() if k != "report"}
    payload.update({"rows": rows, "honesty": checks, "code_sensitivity": code_sensitivity(rows), "plots": plots})
    write_json(out / "results.json", payload)
    return {"markdown": str(out / "results.md"), "json": str(out / "results.json"), "plots": str(plots_dir)}
