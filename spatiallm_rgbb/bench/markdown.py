"""Benchmark report text: ``results.md`` (the reading gate, the probe, the tables with their prior floors and the
corrected-protocol columns, the reading diagnostic, efficiency, the honesty checks)."""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .metrics import CORRECTED_METRICS, HEADLINE_METRICS, LOWER_IS_BETTER, METRICS, NLL_METRICS, SLICE_METRICS
from .stats import LABELS, code_sensitivity
from .variants import VARIANTS

FLOORS = ["floor_constant", "floor_random"]
# the columns of the comparison tables: official and corrected (F1c / Missc) side by side
COMPACT_METRICS: Tuple[Tuple[str, str], ...] = (
    ("wall_f1@0.25", "Wall F1@.25"), ("corr_wall_f1@0.25", "Wall F1c@.25"),
    ("door_f1@0.25", "Door F1@.25"), ("corr_door_f1@0.25", "Door F1c@.25"),
    ("window_f1@0.25", "Win F1@.25"), ("corr_window_f1@0.25", "Win F1c@.25"),
    ("layout_f1@0.25", "Layout F1@.25"), ("corr_layout_f1@0.25", "Layout F1c@.25"),
    ("box_f1@0.25", "Box F1@.25"), ("corr_box_f1@0.25", "Box F1c@.25"),
    ("corr_opening_miss@0.25", "Opening Missc@.25"), ("nll_door", "NLL door"),
)
CORRECTED_NOTE = ("F1c / Missc: the same evaluation with `corrected_distance` and `corrected_box_z` (the official "
                  "plane test is signed, so a wall parallel to the truth on one side matches at any distance; the "
                  "official box z overlap is shifted). The floor rows answer without looking at the points; a model "
                  "row at or below them has learned nothing the prior does not give.")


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



def _header(bench: Mapping[str, Any], command: Optional[str]) -> List[str]:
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
        f"`{cfg['llm_overrides']}`, point encoder overrides `{cfg.get('point_overrides') or {}}`, scene overrides "
        f"`{cfg.get('scene_overrides') or {}}`, answer target `{cfg.get('target', 'all')}`, num_bins {cfg['num_bins']} "
        f"(grid and layout bins {32 / cfg['num_bins']:.3f} m). "
        + (_training_sentence(cfg) if any(t.get("status") == "ok" for t in bench.get("tasks") or [])
           or not bench.get("calibration") else _calibration_sentence(cfg)),
        "",
    ]
    ref = bench.get("reference", {}).get("gt_quantized")
    if ref:
        lines += [f"Ceiling: the ground truth after the shift + discretization round trip scores layout F1@.25 "
                  f"{_f(ref.get('layout_f1@0.25'))} / @.5 {_f(ref.get('layout_f1@0.5'))}, box F1@.25 "
                  f"{_f(ref.get('box_f1@0.25'))} at num_bins {cfg['num_bins']} (answer target `{cfg.get('target', 'all')}`).", ""]
    return lines


def _training_sentence(cfg: Mapping[str, Any]) -> str:
    """How the variants were pretrained / trained / decoded (the header of a run with variant tasks)."""
    return ((f"Pretraining (stand-in for a released checkpoint): the raw-input host of each encoder trained "
             f"{cfg['pretrain_steps']} steps (lr {cfg['pretrain_learning_rate']:g}, seed {cfg['pretrain_seed']}) once; "
             "every variant of that encoder starts from it and then trains as below. "
             if cfg.get("pretrain_steps") else "No pretraining: every variant trains its host from random weights. ")
            + f"Training: stock `transformers.Trainer`, {cfg['steps']} steps x batch {cfg['batch_size']}, AdamW lr "
            f"{cfg['learning_rate']:g} cosine, warmup {cfg['warmup_steps']}, identical for every variant; seeds "
            f"{list(cfg['seeds'])} (multi-seed rows) / {cfg['seeds'][0]} (single-seed rows). Decoding: greedy, one "
            f"scene per `generate` call. Plugin config: package defaults `RGBBConfig()` plus `{cfg['base_rgbb'] or {}}` "
            "for every wrapped variant, only the listed term switched off in the ablations. Cells: mean ± sample std "
            "over seeds.")


def _calibration_sentence(cfg: Mapping[str, Any]) -> str:
    """How the calibration arms were trained (the header of a calibration-only run)."""
    return (f"Calibration only (no variant tasks): each arm ({', '.join(f'`{v}`' for v in cfg['calibration_variants'])}) "
            f"trains the host from the same random weights (seed {cfg['pretrain_seed']}) with the stock "
            f"`transformers.Trainer`, {cfg['calibration_steps']} steps x batch {cfg['batch_size']}, AdamW lr "
            f"{cfg['pretrain_learning_rate']:g} cosine, warmup {cfg['warmup_steps']}; evaluated every "
            f"{cfg['calibration_every']} steps with greedy decoding. Plugin config: package defaults `RGBBConfig()` "
            f"plus `{cfg['base_rgbb'] or {}}` and the arm's own overrides. Single seed.")


def gate_section(bench: Mapping[str, Any]) -> List[str]:
    """The reading gate's numbers and verdict (see :mod:`.gate`)."""
    gate = bench.get("gate")
    if not gate:
        return []
    th = gate.get("thresholds", {})
    ok = gate.get("checks", {})

    smoke = bench["config"].get("preset") == "quick"

    def mark(key):
        return "(smoke run)" if smoke else "pass" if ok.get(key) else "FAIL"

    lines = ["## Reading gate: does the raw host read its points?", "",
             "The pretrained raw-input host (the one every variant starts from), on the test split. Only when it "
             "passes can an input variant make a difference that the table could show.", "",
             "| check | value | needed | |", "|---|---|---|---|",
             f"| wall-line gap (other scene's points - own), nats / token | {_f(gate.get('wall_gap'), 4)} | >= "
             f"{th.get('wall_gap')} | {mark('wall_gap')} |",
             f"| decoded room extent vs truth, Pearson r | {_f(gate.get('extent_corr'))} | >= {th.get('extent_corr')} | "
             f"{mark('extent_corr')} |",
             f"| corrected wall F1@.25 | {_f(gate.get('wall_f1_corrected'))} | > constant floor "
             f"{_f(gate.get('constant_wall_f1_corrected'))} | {mark('wall_f1_corrected')} |", "",
             f"Official wall F1@.25 of the same answers {_f(gate.get('wall_f1'))} (constant floor "
             f"{_f(gate.get('constant_wall_f1'))}); mean absolute room-extent error {_f(gate.get('extent_mae_m'))} m.", "",
             _gate_verdict(gate, bench["config"].get("preset") == "quick")]
    skipped = bench.get("skipped_variants") or []
    if skipped:
        lines += ["", f"The LLM ablation was skipped (`require_gate`): {', '.join(f'`{v}`' for v in skipped)}."]
    return lines + [""]


CALIBRATION_COLUMNS: Tuple[Tuple[str, str, int], ...] = (
    ("step", "step", 0), ("nll_door", "NLL door", 3), ("door_gap", "door gap", 4), ("wall_gap", "wall gap", 4),
    ("wall_id_acc", "wall-id acc", 3), ("wall_id_prior_acc", "prior", 3), ("along_wall_err_m", "along-wall err (m)", 2),
    ("along_wall_mean_err_m", "mean baseline (m)", 2), ("door_attention_ratio", "door attention (x uniform)", 2),
    ("door_f1@0.25", "Door F1@.25", 3), ("corr_door_f1@0.25", "Door F1c@.25", 3), ("corr_wall_f1@0.25", "Wall F1c@.25", 3),
    ("extent_corr", "extent r", 2), ("door_count_acc", "door count acc", 2), ("door_count_prior_acc", "prior", 2),
)


def calibration_section(bench: Mapping[str, Any]) -> List[str]:
    """The calibration run's curves, one table per arm (see :mod:`.calibrate`)."""
    cal = bench.get("calibration")
    if not cal:
        return []
    lines = ["## Calibration: does door reading emerge? (one long run per arm)", "",
             f"Each arm trains the seeded random host on the door task for {cal.get('steps')} steps (the same data "
             f"order, schedule and seed), evaluated every {cal.get('every')} steps on the test split. Door gap: "
             "teacher-forced door-line loss with another scene's points minus with its own (0: the door lines do not "
             "depend on the points). Wall-id accuracy: the wall id of each true door line, teacher-forced, beside "
             "always answering the training doors' most common id. Along-wall error: the door position decoded "
             "given the true answer up to its wall id, against the training doors' mean position along their wall. "
             "Door attention: attention from door-line positions to point tokens holding door points, relative to "
             "their share of the point tokens (1: uniform). Door count: decoded number of doors equal to the truth, "
             "beside always answering the training scenes' most common count (a target an averaging reader can get).",
             ""]
    for name, arm in (cal.get("arms") or {}).items():
        curve = arm.get("curve") or []
        if arm.get("finished", True):
            state = f"{arm.get('train_time_s', 0) / 60:.0f} min"
        else:
            state = (f"UNFINISHED: evaluated up to step {curve[-1]['step'] if curve else 0} of {cal.get('steps')}; "
                     "the run was stopped or is still going")
        lines += [f"**`{name}`** ({arm.get('label', name)}; {state})", "",
                  "| " + " | ".join(c[1] for c in CALIBRATION_COLUMNS) + " |",
                  "|" + "---|" * len(CALIBRATION_COLUMNS)]
        for e in curve:
            lines.append("| " + " | ".join(str(e.get(k)) if d == 0 else _f(e.get(k), d) for k, _, d in CALIBRATION_COLUMNS)
                         + " |")
        lines.append("")
    return lines


def probe_section(bench: Mapping[str, Any]) -> List[str]:
    """The mechanism probe's tables, frozen and joint (see :mod:`.probe`)."""
    probe = bench.get("probe")
    if not probe:
        return []
    if "targets" not in probe:
        return ["## Mechanism probe", "", f"The probe failed: {probe.get('error')}", ""]
    c = probe.get("config", {})
    lines = ["## Mechanism probe: does the code survive the encoder's pooling? (no LLM)", "",
             f"Per point-token read-out on {probe.get('num_train_scenes')} training / {probe.get('num_test_scenes')} "
             f"held-out scenes, seeds {list(c.get('probe_seeds', []))}, {probe.get('tokens_per_scene_mean') or 0:.0f} "
             "tokens per scene. Target: does a token hold points of a door / window / furniture (token positive "
             "rates " + ", ".join(f"{k} {v:.3f}" for k, v in (probe.get("positive_rate") or {}).items()) + "). "
             "`thin`: door / window tokens of openings of width <= Q1 against every negative token; `clutter`: "
             "furniture tokens of scenes with furniture count >= Q3. Cells: AUC / AP, mean ± seed std.", ""]
    tables = (("Frozen encoder (random init; code columns initialised like the other stem columns), linear head "
               f"only ({probe.get('frozen_head_steps')} full-batch steps)",
               [f"frozen_{v}" for v in ("raw", "rgbb", "random_code")]),
              (f"Encoder + linear head trained together ({c.get('probe_steps')} steps, lr {c.get('probe_learning_rate')}, "
               "one scene per step); `rgbb_shift` reads the tokens after the shift hook",
               ["raw", "rgbb", "random_code", "rgbb_shift"]))
    for title, variants in tables:
        if not any(v in per for per in probe["targets"].values() for v in variants):
            continue
        lines += [f"{title}:", "", "| target | " + " | ".join(f"{v} AUC | {v} AP" for v in variants) + " |",
                  "|---|" + "---|---|" * len(variants)]
        for t, per in probe["targets"].items():
            cells = []
            for v in variants:
                e = per.get(v) or {}
                cells += [_ms(e.get("auc_mean"), e.get("auc_std")), _ms(e.get("ap_mean"), e.get("ap_std"))]
            lines.append(f"| {t} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _ms(mean: Optional[float], std: Optional[float]) -> str:
    if mean is None:
        return "-"
    return f"{mean:.3f}" + (f" ± {std:.3f}" if std is not None else "")


def _tables(rows: Mapping[str, Mapping], plots: Mapping[str, Any]) -> List[str]:
    lines = ["## Headline: raw input vs RGBB (official and corrected F1, prior floors)", "", CORRECTED_NOTE, ""]
    lines += _table(rows, FLOORS + ["raw", "rgbb_noshift", "full", "random_code"], COMPACT_METRICS) + [""]
    lines += ["## Component ablations (paper Table 4)", "",
              "+: no retraining (inference-time input edit on the trained full model).", ""]
    lines += _table(rows, FLOORS + ["full", "no_ratio", "no_budget", "no_entropy", "full@perturb"], COMPACT_METRICS) + [""]
    lines += ["## Controlled interface diagnostics (paper Table 5)", ""]
    lines += _table(rows, FLOORS + ["full", "random_code", "naive_fusion", "rgbb_noshift"], COMPACT_METRICS) + [""]
    ctrl = FLOORS + ["raw", "full"] + sorted([k for k in rows if k.startswith("full@intensity_")],
                                             key=lambda k: -float(k.rsplit("_", 1)[1]))
    lines += ["## Control strength: code intensity at inference (no retraining)", "",
              "The point-input reference is the raw-input model. The controls run on the first seed's trained `full` "
              "model (`control_seeds`); the Honesty section compares each with that seed's plain evaluation.", ""]
    lines += _table(rows, ctrl, COMPACT_METRICS) + [""]
    if plots.get("control_curve"):
        lines += [f"![control-strength curve]({plots['control_curve']})", ""]
    order = FLOORS + [v.name for v in VARIANTS] + [k for k in rows if "@" in k]
    present = [k for k in order if k in rows]
    lines += ["## Every column, official protocol", ""] + _table(rows, present, METRICS) + [""]
    lines += ["## Every column, corrected protocol", ""] + _table(rows, present, CORRECTED_METRICS) + [""]
    lines += ["## Failure slices", "", "Thin openings: GT doors/windows of width <= Q1; cluttered: scenes with "
              "furniture count >= Q3; low support: scenes with point count <= Q1 (test split, ties included).", ""]
    lines += _table(rows, present, SLICE_METRICS + (("valid_line_rate", "Valid lines"),)) + [""]
    lines += ["## Teacher-forced held-out loss (diagnostic)", "",
              "Next-token loss (nats / token, lower is better) of the ground-truth test answers, per kind of layout "
              "line: low-variance evidence of whether an input makes the right layout more likely, also where greedy "
              "decoding does not yet reach the IoU thresholds. Not a paper metric.", ""]
    lines += _table(rows, [k for k in present if not k.startswith("floor_")], NLL_METRICS) + [""]
    return lines


def render_markdown(bench: Mapping[str, Any], rows: Mapping[str, Mapping], checks: List[Dict[str, Any]],
                    plots: Mapping[str, Any], command: Optional[str] = None) -> str:
    """The whole ``results.md``."""
    lines = _header(bench, command) + gate_section(bench) + probe_section(bench)
    if plots.get("probe"):
        lines += [f"![mechanism probe]({plots['probe']})", ""]
    lines += calibration_section(bench)
    if plots.get("calibration"):
        lines += [f"![calibration curves]({plots['calibration']})", ""]
    trained = [k for k in rows if not k.startswith("floor_")]
    if trained:
        lines += _tables(rows, plots)
        order = [v.name for v in VARIANTS]
        lines += reading_section(bench, rows, [k for k in order if k in rows])
        lines += ["## Backbone swap (Utonia-like encoder, installed with `swap_backbone` before training)", ""]
        lines += _table(rows, ["raw", "full", "utonia_raw", "utonia_full"], COMPACT_METRICS) + [""]
        lines += _efficiency_honesty(bench, rows, checks)
    elif rows:
        lines += ["## Prior floors", "", CORRECTED_NOTE, ""] + _table(rows, FLOORS, COMPACT_METRICS) + [""]
    if plots.get("bars"):
        lines += ["## Plots", ""] + [f"- [{LABELS.get(k, k)}]({p})" for k, p in plots["bars"].items()] + [""]
    failed = [t for t in bench["tasks"] if t.get("status") != "ok"]
    if failed:
        lines += ["## Failed tasks", ""] + [f"- {t['variant']} seed {t['seed']}: {t.get('error')}" for t in failed] + [""]
    return "\n".join(lines)


def _efficiency_honesty(bench: Mapping[str, Any], rows: Mapping[str, Mapping], checks: List[Dict[str, Any]]) -> List[str]:
    """The efficiency table and the honesty section."""
    lines = ["## Efficiency", "",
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
    return lines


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


def _gate_verdict(gate: Mapping[str, Any], smoke: bool) -> str:
    if smoke:
        return ("**Smoke run: the gate is not judged** (a few steps on a few scenes read nothing from the points by "
                "design; the real run judges it).")
    if gate.get("passed"):
        return "**Gate passed.**"
    return ("**Gate FAILED.** The host answers (mostly) from the language prior; no variant comparison below can "
            "be attributed to its input.")


def _f(v: Optional[float], digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


# ============================================================================================== plots
