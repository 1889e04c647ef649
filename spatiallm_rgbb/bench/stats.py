"""Benchmark statistics: rows (variant x condition) aggregated over seeds, paired comparisons, code sensitivity.

Rows are (variant, condition): a trained variant's plain evaluation (``base``) or one of its inference-only
controls. Every metric is reported as mean and sample standard deviation (ddof 1) over the seeds the row was run
with, and the number of seeds. The "Honesty" section compares the pairs the paper's claims rest on: a difference
counts as *beyond seed spread* only when it exceeds twice the pooled seed standard deviation of the two rows; for
single-seed rows the spread of the headline ``full`` row stands in (and the text says so).
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .metrics import (
    CORRECTED_METRICS, HEADLINE_METRICS, METRICS, NLL_METRICS, READING_METRICS, SLICE_METRICS,
)
from .variants import VARIANTS, default_controls

ALL_METRICS = (METRICS + CORRECTED_METRICS + SLICE_METRICS + NLL_METRICS + READING_METRICS
               + (("valid_line_rate", "Valid lines"),))
LABELS = dict(ALL_METRICS)
FLOOR_LABELS = {
    "floor_constant": "Floor: constant answer (best single training layout)",
    "floor_random": "Floor: a random training layout per scene",
}
VARIANT_LABELS = {**{v.name: v.label for v in VARIANTS}, **FLOOR_LABELS}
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
    ("raw", "floor_constant", "raw host vs the constant-answer floor"),
    ("full", "floor_constant", "full interface vs the constant-answer floor"),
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
    for task in list(bench["tasks"]) + list(bench.get("floors") or []):
        if task.get("status") != "ok":
            continue
        for cond, entry in task["conditions"].items():
            grouped.setdefault(row_key(task["variant"], cond), []).append((task, entry))
    controls = {c.name: c.label for c in default_controls(bench["config"].get("perturb_fraction", 0.3),
                                                          bench["config"].get("intensities", (0.75, 0.5, 0.25)))}
    order = {name: i for i, name in enumerate(VARIANT_LABELS)}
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
