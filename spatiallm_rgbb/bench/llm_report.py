"""Tier 2's report: ``llm.md`` (the arms' table beside the floors, the gate, the optimizers) and the loss plot.

Split from :mod:`spatiallm_rgbb.bench.llm` (which trains and scores); this module only formats a finished report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Optional

__all__ = ["fmt", "plot_losses", "render_markdown"]


def fmt(v, digits: int = 3) -> str:
    """A number with ``digits`` decimals, ``-`` for None."""
    return "-" if v is None else f"{v:.{digits}f}"


_f = fmt

_TABLE = (("wall_gap", "wall gap"), ("door_gap", "door gap"), ("extent_corr", "extent r"),
          ("corr_wall_f1@0.25", "corr wall F1@.25"), ("corr_door_f1@0.25", "corr door F1@.25"),
          ("corr_window_f1@0.25", "corr win F1@.25"), ("corr_opening_miss@0.25", "corr opening Miss@.25"),
          ("nll_all", "held-out NLL"), ("final_loss", "train loss"), ("code_stem_norm", "W_code norm"),
          ("code_stem_share", "code share"))


def _cell(entry: Optional[Mapping[str, Any]]) -> str:
    if not entry or entry.get("mean") is None:
        return "-"
    s = f"{entry['mean']:.3f}"
    if entry.get("std") is not None:
        s += f" ± {entry['std']:.3f}"
    return s


def render_markdown(report: Mapping[str, Any]) -> str:
    cfg, gate = report["config"], report["gate"]
    lines = ["# Tier 2: an LLM host on fresh scenes (issue 19)", ""]
    arm_s = sum((a["train"].get("train_time_s") or 0.0) for a in report.get("arms", []))
    lines.append(f"Machine: {report['machine'].get('gpu') or report['machine']['cpu']} ({report['machine']['device']}, "
                 f"torch {report['machine']['torch']}); wall time of the command {report['wall_time_s'] / 60:.1f} min; "
                 f"the arms' training {arm_s / 60:.1f} min in all.")
    if report.get("command"):
        lines += ["", "Command:", "", "```", report["command"], "```"]
    if report.get("note"):
        lines += ["", report["note"]]
    lines += ["", f"Setup: every training sample a fresh `{cfg['scene_preset']}` scene (overrides "
              f"{cfg['scene_overrides']}), " + ("with SpatialLM's training augmentation (90° z-rotations, scale U(0.75, 1.25), "
              "train-mode grid sampling)" if cfg["augment"] else "not augmented") + f" and its code on its points; target `{cfg['target']}`; "
              f"{cfg['steps']} steps x batch {cfg['batch_size']} per arm at lr {cfg['learning_rate']}; host LLM "
              f"{cfg['llm_overrides']}, encoder {cfg['point_overrides'] or 'tiny preset'}, num_bins {cfg['num_bins']}; "
              f"encoder warm start: {report['warm_start'].get('source')} ({report['warm_start'].get('steps')} steps); "
              f"decoder from its seeded random start; seeds {cfg['seeds']}; {cfg['test_scenes']} held-out scenes.", ""]
    verdict = "PASSED" if gate["passed"] else "FAILED"
    lines += [f"**Gate ({gate.get('arm')}): {verdict}** — wall gap {_f(gate['wall_gap'])} (>= "
              f"{gate['thresholds']['wall_gap']}), extent r {_f(gate['extent_corr'])} (>= "
              f"{gate['thresholds']['extent_corr']}), corrected wall F1@.25 {_f(gate['wall_f1_corrected'])} vs constant "
              f"floor {_f(gate['constant_wall_f1_corrected'])}.", ""]
    if not gate["passed"]:
        lines += ["The raw host does not pass the gate: the comparison below is exploratory (a null result here "
                  "says the host does not read its points well enough to show a difference, not that the code does "
                  "nothing)." + (f" Not run (gate failed): {', '.join(report['not_run_gate_failed'])}."
                                 if report.get("not_run_gate_failed") else ""), ""]
    if report.get("skipped_for_budget"):
        lines += [f"Left out for the time budget: {', '.join(report['skipped_for_budget'])}.", ""]
    lines += ["| arm | " + " | ".join(h for _, h in _TABLE) + " |", "|---" * (len(_TABLE) + 1) + "|"]
    for variant, row in report["llm"].items():
        seeds = (row.get("wall_gap") or {}).get("seeds", [])
        lines.append(f"| {variant} ({len(seeds)} seed{'s' if len(seeds) != 1 else ''}) | "
                     + " | ".join(_cell(row.get(k)) for k, _ in _TABLE) + " |")
    for name, row in report.get("floors", {}).items():
        lines.append(f"| {name} | - | - | - | {_f(row.get('corr_wall_f1@0.25'))} | {_f(row.get('corr_door_f1@0.25'))} | "
                     f"{_f(row.get('corr_window_f1@0.25'))} | {_f(row.get('corr_opening_miss@0.25'))} | - | - | - | - |")
    opt = sorted({(a["variant"], a["train"].get("optimizer"), json.dumps(a["train"].get("lr_groups")))
                  for a in report.get("arms", [])})
    if opt:
        lines += ["", "Optimizers: " + "; ".join(
            f"{v}: {o}" + ("" if g == "null" else " (" + ", ".join(f"{x['name']} lr {x['lr']:g}" for x in json.loads(g)
                                                                   if x.get("params")) + ")") for v, o, g in opt) + "."]
    lines += ["", "Mean ± sample std over seeds. Gaps: held-out loss (nats/token) of the wall / door lines with another "
              "scene's points minus with the scene's own (how much the host reads its points). Corrected F1: the "
              "project's evaluation with the corrected plane distance (`corr_` columns).", ""]
    return "\n".join(lines) + "\n"


def plot_losses(report: Mapping[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.5))
    variants = list(dict.fromkeys(arm["variant"] for arm in report["arms"]))
    seeds = list(dict.fromkeys(arm["seed"] for arm in report["arms"]))
    styles = ("-", "--", ":", "-.")
    for arm in report["arms"]:  # colour: arm, line style: seed
        hist = arm["train"]["loss_history"]
        ax.plot([h["step"] for h in hist], [h["loss"] for h in hist], color=f"C{variants.index(arm['variant']) % 10}",
                ls=styles[seeds.index(arm["seed"]) % len(styles)], lw=1.2, label=f"{arm['variant']} s{arm['seed']}")
    ax.set_xlabel("step (each sample a fresh scene)")
    ax.set_ylabel("training loss (nats/token, log)")
    ax.set_yscale("log")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
