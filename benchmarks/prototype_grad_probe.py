#!/usr/bin/env python
"""Full fine-tune: does running the class-filtered passes without autograd cost quality? (no LLM)

With the encoder training, ``RGBBConfig.prototype_grad="auto"`` (the default until this measurement; now
``"never"``) runs the plugin's class-filtered
encoder passes (the ones that make the class prototypes) WITH autograd, so the prototypes' gradient reaches the
encoder and the stem's code columns through them; ``"never"`` runs them under ``no_grad`` (the code's gradient
flows through the main pass only), which is cheaper (step time, peak memory). This measures the quality side on
the JOINT mechanism probe (``spatiallm_rgbb.bench.probe``: encoder + plugin + a linear per-token read-out of
door / window / furniture trained together, ``reading`` scenes with invisible openings: the door / window geometry
is not in xyz, only the code carries it), per host lr and seed, arms:

* ``raw``: the unwrapped host (the probe's ``raw`` variant);
* ``shift_auto``: the probe's ``rgbb_shift`` (the package defaults, tokens read after the shift hook) with
  ``prototype_grad="auto"``;
* ``shift_never``: as ``shift_auto`` with ``prototype_grad="never"``;
* ``noshift``: wrapped without the shift (the probe's ``rgbb``; no filtered passes at all), a reference.

Same seed: same encoder start, same code start, same head start across arms. Per run: door / window / furniture
AUC and AP on held-out scenes, CPU seconds per training step (``time.process_time``), the ``W_code`` norm and code
share, and after training one train-mode forward with a pre-hook on the point backbone counting its calls with
and without autograd (``backbone_calls``: the main pass and the filtered passes). Runs are cached under
``OUT/runs/`` (resumable). Writes ``OUT/prototype_grad_probe.json`` and ``OUT/prototype_grad_probe.md``::

    python benchmarks/prototype_grad_probe.py --data DATA --out docs/bench/evidence/prototype_grad

DATA: a ``reading`` scene folder with invisible openings, as ``benchmarks/code_start.py --generate`` writes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
from code_start import (TARGETS, _bench_config, _scenes, add_data_arguments, ensure_data,  # noqa: E402
                        machine_line)  # the code-start sweep's data, host and flags

# arm: (probe variant, prototype_grad)
ARMS = {
    "raw": ("raw", None),
    "shift_auto": ("rgbb_shift", "auto"),  # the default when these results were measured
    "shift_never": ("rgbb_shift", "never"),
    "noshift": ("rgbb", None),
}
# (arm, against): per-seed AUC differences reported (same host lr and seed)
PAIRS = (("shift_never", "shift_auto"), ("shift_auto", "raw"), ("shift_never", "raw"), ("noshift", "raw"),
         ("shift_auto", "noshift"))


def _write(path: Path, data: Dict[str, Any]) -> None:
    from spatiallm_rgbb.atomic_io import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(data, indent=1))


def run_name(lr: float, arm: str, seed: int) -> str:
    return f"lr{lr:g}_{arm}_seed{seed}"


def backbone_calls(model, tokenizer, scene: Dict[str, Any], variant: str) -> Dict[str, int]:
    """One train-mode forward (autograd on) of ``scene``: how many point-backbone calls ran with autograd enabled
    (``grad``) and without (``no_grad``): the main pass, and for the shift its class-filtered passes."""
    import torch
    from spatiallm_rgbb.bench import probe as P

    seen: List[bool] = []
    handle = model.point_backbone.register_forward_pre_hook(lambda m, a: seen.append(torch.is_grad_enabled()))
    capture = P.TokenCapture(model)
    ids = tokenizer("<|point_start|><|point_pad|><|point_end|>", add_special_tokens=False,
                    return_tensors="pt")["input_ids"]
    was_training = model.training
    model.train()
    try:
        with torch.enable_grad():
            P._tokens(model, capture, ids, scene, variant)
    finally:
        handle.remove()
        capture.remove()
        model.train(was_training)
    return {"grad": sum(seen), "no_grad": len(seen) - sum(seen)}


def run_one(args: argparse.Namespace, lr: float, arm: str, seed: int) -> Dict[str, Any]:
    """Train and score one (host lr, arm, seed) (cached: ``runs/<name>.json``)."""
    path = Path(args.out) / "runs" / f"{run_name(lr, arm, seed)}.json"
    if path.is_file():
        return json.loads(path.read_text())
    import torch
    from spatiallm_rgbb import get_plugin, is_wrapped
    from spatiallm_rgbb.bench import probe as P

    torch.set_num_threads(1)
    tokenizer, train, test = _scenes(args)
    cfg = _bench_config(args)
    variant, grad = ARMS[arm]
    training = P.ProbeTraining(host_lr=lr, head_lr=args.head_lr, plugin_lr=args.plugin_lr,
                               log_every=args.log_every, keep_model=True, prototype_grad=grad)
    res = P.train_probe(variant, seed, train, test, tokenizer, cfg, training)
    model = res["model"]
    out = {"host_lr": lr, "arm": arm, "seed": seed, "variant": variant, "prototype_grad": grad,
           "scores": P.score_probe(res["per_scene"], test), "train_s": res["train_s"],
           "train_cpu_s": res["train_cpu_s"], "steps": args.steps,
           "s_per_step": res["train_cpu_s"] / max(1, args.steps), "final_loss": res["final_loss"],
           "code_usage": res["code_usage"], "backbone_calls": backbone_calls(model, tokenizer, train[0], variant)}
    if is_wrapped(model):
        plugin = get_plugin(model)
        out.update(prototype_grad_resolved=plugin.config.prototype_grad,
                   code_stem_norm_start=float(res["start_state"]["plugin"]["code_stem.weight"].norm()),
                   code_stem_norm_end=float(plugin.code_stem.weight.detach().norm()))
    _write(path, out)
    s = out["scores"]
    print(f"[prototype_grad] {run_name(lr, arm, seed)}: door AUC {s['door']['auc']:.3f} window "
          f"{s['window']['auc']:.3f} furniture {s['furniture']['auc']:.3f}; {out['s_per_step']:.3f} CPU s/step; "
          f"backbone calls {out['backbone_calls']}", flush=True)
    return out


def _ms(vals):
    import numpy as np

    vals = [v for v in vals if v is not None]
    return (float(np.mean(vals)) if vals else None), (float(np.std(vals, ddof=1)) if len(vals) > 1 else None)


def summarize(results: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """``{host_lr: {arm: {target: {auc_mean, auc_std, ap_mean, ap_std, auc, ap}, s_per_step, seeds, ...}}}``."""
    table: Dict[str, Any] = {}
    groups: Dict[tuple, List[Dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((f"{r['host_lr']:g}", r["arm"]), []).append(r)
    for (lr, arm), rs in groups.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        row: Dict[str, Any] = {"seeds": [r["seed"] for r in rs]}
        for t in TARGETS:
            auc, ap = [r["scores"][t]["auc"] for r in rs], [r["scores"][t]["ap"] for r in rs]
            (am, asd), (pm, psd) = _ms(auc), _ms(ap)
            row[t] = {"auc_mean": am, "auc_std": asd, "ap_mean": pm, "ap_std": psd, "auc": auc, "ap": ap}
        row["s_per_step"], row["s_per_step_std"] = _ms([r["s_per_step"] for r in rs])
        row["code_stem_norm_end"] = _ms([r.get("code_stem_norm_end") for r in rs])[0]
        last = [r["code_usage"][-1] for r in rs if r.get("code_usage")]
        row["code_stem_share"] = _ms([u.get("code_stem_share") for u in last])[0] if last else None
        row["backbone_calls"] = rs[0]["backbone_calls"]
        table.setdefault(lr, {})[arm] = row
    return table


def paired(results: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """``{host_lr: {"<arm> - <against>": {target: {auc_mean, auc_std, auc_diffs, ap_mean, ap_diffs, seeds}}}}``."""
    import numpy as np

    by = {(f"{r['host_lr']:g}", r["arm"], r["seed"]): r["scores"] for r in results}
    out: Dict[str, Any] = {}
    for lr in sorted({k[0] for k in by}, key=float, reverse=True):
        for arm, against in PAIRS:
            seeds = sorted(s for (l, a, s) in by if l == lr and a == arm and (lr, against, s) in by)
            if not seeds:
                continue
            row: Dict[str, Any] = {}
            for t in TARGETS:
                cell: Dict[str, Any] = {"seeds": seeds}
                for m in ("auc", "ap"):
                    d = [by[(lr, arm, s)][t][m] - by[(lr, against, s)][t][m] for s in seeds
                         if by[(lr, arm, s)][t][m] is not None and by[(lr, against, s)][t][m] is not None]
                    cell[f"{m}_mean"] = float(np.mean(d)) if d else None
                    cell[f"{m}_std"] = float(np.std(d, ddof=1)) if len(d) > 1 else None
                    cell[f"{m}_diffs"] = d
                row[t] = cell
            out.setdefault(lr, {})[f"{arm} - {against}"] = row
    return out


def _fmt(x: Optional[float], nd: int = 3) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _pm(m: Optional[float], s: Optional[float]) -> str:
    return _fmt(m) + (f" ± {s:.3f}" if s is not None else "")


def markdown(table: Dict[str, Any], meta: Dict[str, Any], pairs: Dict[str, Any]) -> str:
    lines = ["# Full fine-tune: class-filtered passes with autograd (`prototype_grad=\"auto\"`) or without "
             "(`\"never\"`)", "",
             f"Command: `{meta['command']}`", "",
             f"Machine: {meta['machine']}; wall time {meta['wall_s'] / 60:.1f} min (this invocation; cached runs "
             f"are reused); seeds {meta['seeds']}; {meta['train_scenes']} training / {meta['test_scenes']} held-out "
             "`reading` scenes with invisible openings (the door / window geometry is not in xyz: only the code "
             "carries it); READING_P4 encoder sizes.", "",
             f"The joint mechanism probe: encoder + plugin + a linear per-token head trained together for "
             f"{meta['steps']} steps (AdamW, one scene per step), host lr as in the rows, plugin lr "
             f"{meta['plugin_lr']:g}, head lr {meta['head_lr']:g}. Arms: `raw` (unwrapped), `shift_auto` (the "
             "package defaults with `prototype_grad=\"auto\"`, tokens read after the shift: the filtered passes run "
             "with autograd since the encoder trains), "
             "`shift_never` (the same with `prototype_grad=\"never\"`: filtered passes under no_grad), `noshift` "
             "(`use_shift=False`: code columns only, no filtered passes). Same seed: same encoder, code and head "
             "start in every arm.", "",
             "Cells: held-out per-token AUC (AP for door), mean ± seed std. `s/step`: CPU seconds per training step "
             "(process time, one thread, shared machine) and its ratio to `raw` of the same lr; `calls g/ng`: point "
             "backbone calls with / without autograd in one train-mode forward after training (main pass + filtered "
             "passes); `|W_code|`: end norm; `share`: the code term's RMS over the stem pre-activation's at the end.",
             "",
             "| host lr | arm | door AUC | window AUC | furniture AUC | door AP | s/step (× raw) | calls g/ng | "
             "\\|W_code\\| | share |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for lr in sorted(table, key=float, reverse=True):
        raw = table[lr].get("raw", {}).get("s_per_step")
        for arm in [a for a in ARMS if a in table[lr]]:
            row = table[lr][arm]
            cells = [_pm(row[t]["auc_mean"], row[t]["auc_std"]) for t in TARGETS]
            cells.append(_pm(row["door"]["ap_mean"], row["door"]["ap_std"]))
            sps = row["s_per_step"]
            ratio = f" ({sps / raw:.2f}×)" if raw and sps else ""
            calls = row["backbone_calls"]
            lines.append(f"| {lr} | {arm} | " + " | ".join(cells) + f" | {_fmt(sps)}{ratio} | "
                         f"{calls['grad']}/{calls['no_grad']} | {_fmt(row['code_stem_norm_end'])} | "
                         f"{_fmt(row['code_stem_share'])} |")
    lines += ["", "Paired AUC differences (same lr and seed), mean ± std over seeds, and the per-seed values:", "",
              "| host lr | difference | door | window | furniture | door AP |", "|---|---|---|---|---|---|"]
    for lr, rows in pairs.items():
        for name, row in rows.items():
            cells = []
            for t, m in [(t, "auc") for t in TARGETS] + [("door", "ap")]:
                c = row[t]
                cells.append("–" if c[f"{m}_mean"] is None else f"{c[f'{m}_mean']:+.3f}"
                             + (f" ± {c[f'{m}_std']:.3f}" if c[f"{m}_std"] is not None else "")
                             + " (" + ", ".join(f"{d:+.3f}" for d in c[f"{m}_diffs"]) + ")")
            lines.append(f"| {lr} | {name} | " + " | ".join(cells) + " |")
    if meta.get("note"):
        lines += ["", meta["note"]]
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_data_arguments(ap, Path("docs/bench/evidence/prototype_grad"))
    ap.add_argument("--host_lrs", type=float, nargs="+", default=[3e-3, 1e-5],
                    help="encoder lrs: the bench's 3e-3 and SpatialLM's full fine-tune 1e-5")
    ap.add_argument("--plugin_lr", type=float, default=1e-3, help="the plugin group's lr (RGBBConfig.plugin_lr)")
    ap.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--note", default="", help="a line appended to the report")
    args = ap.parse_args(argv)
    ensure_data(ap, args, _bench_config(args))
    t0 = time.perf_counter()
    results = [run_one(args, lr, arm, seed) for lr in args.host_lrs for seed in args.seeds for arm in args.arms]
    table, pairs = summarize(results), paired(results)
    meta = {"command": "python benchmarks/prototype_grad_probe.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": machine_line(),
            "wall_s": time.perf_counter() - t0, "steps": args.steps, "host_lrs": args.host_lrs,
            "head_lr": args.head_lr, "plugin_lr": args.plugin_lr, "train_scenes": args.train_scenes,
            "test_scenes": args.test_scenes, "seeds": args.seeds, "arms": args.arms, "note": args.note}
    args.out.mkdir(parents=True, exist_ok=True)
    _write(args.out / "prototype_grad_probe.json", {"meta": meta, "table": table, "paired": pairs,
                                                    "runs": {run_name(r["host_lr"], r["arm"], r["seed"]): r
                                                             for r in results}})
    from spatiallm_rgbb.atomic_io import atomic_write_text

    atomic_write_text(args.out / "prototype_grad_probe.md", markdown(table, meta, pairs))
    print(markdown(table, meta, pairs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
