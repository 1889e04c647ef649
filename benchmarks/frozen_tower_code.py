#!/usr/bin/env python
"""With a frozen pretrained encoder, do the stem's code columns need to train? (no LLM)

SpatialLM's frozen-encoder recipes (``freeze_point_tower``, ``train_proj_only``) leave the plugin's 3 stem code
columns (``W_code``) as the only trainable parameters upstream of the encoder, so training them back-propagates
through the whole frozen tower. This measures what that buys: per seed,

1. ``pretrain``: the raw (unwrapped) host's encoder and a linear per-token read-out trained jointly (the mechanism
   probe's joint ``raw`` run, ``spatiallm_rgbb.bench.probe``) for ``--pretrain_steps`` at ``--host_lr``; its encoder
   state is kept (``OUT/runs/pretrain_seed<S>.pt``): the "pretrained" encoder;
2. arms, each from that encoder state with every ``point_backbone`` parameter frozen (before the plugin is
   attached, as SpatialLM's recipes freeze before training) and a fresh head trained for
   ``--steps`` at ``--head_lr`` (the plugin at ``--plugin_lr``); the code start is seeded identically across arms:

   * ``raw``: unwrapped;
   * ``code_fixed`` / ``code_trained``: wrapped ``RGBBConfig(use_shift=False, code_init="linear")`` with
     ``train_code_stem`` False / True;
   * ``shift_code_fixed`` / ``shift_code_trained``: the shift on (tokens read after the shift hook, as the probe's
     ``rgbb_shift``), ``code_init="linear"``, ``train_code_stem`` False / True;
   * ``code_zero_trained``: the old default, ``code_init="zero"``, trained, no shift;
   * ``code_auto`` / ``shift_code_auto``: ``train_code_stem="auto"`` (the package default since it exists):
     beside the frozen encoder it should behave as ``*_fixed``.

Per run: door / window / furniture AUC and AP on held-out scenes, CPU seconds per training step
(``time.process_time``), the ``W_code`` norm and code share at the start and end, and how far ``W_code`` and the
encoder's parameters moved (max abs change). Runs are cached under ``OUT/runs/`` (resumable). Writes
``OUT/frozen_tower_code.json`` and ``OUT/frozen_tower_code.md``::

    python benchmarks/frozen_tower_code.py --data DATA --out docs/bench/evidence/frozen_tower

DATA: a ``reading`` scene folder with invisible openings, as ``benchmarks/code_start.py --generate`` writes.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
from code_start import (TARGETS, _bench_config, _scenes, add_data_arguments, ensure_data,  # noqa: E402
                        machine_line)  # the code-start sweep's data, host and flags

# (arm, against): per-seed AUC differences reported (same seed: same pretrained encoder, same code start)
PAIRS = (("code_trained", "code_fixed"), ("shift_code_trained", "shift_code_fixed"), ("code_fixed", "raw"),
         ("code_trained", "raw"), ("shift_code_fixed", "raw"), ("shift_code_trained", "raw"),
         ("code_zero_trained", "raw"), ("code_auto", "code_fixed"),
         ("shift_code_auto", "shift_code_fixed"))

# arm: (probe variant, code_init, train_code_stem)
ARMS = {
    "raw": ("raw", None, None),
    "code_fixed": ("rgbb", "linear", False),
    "code_trained": ("rgbb", "linear", True),
    "shift_code_fixed": ("rgbb_shift", "linear", False),
    "shift_code_trained": ("rgbb_shift", "linear", True),
    "code_zero_trained": ("rgbb", "zero", True),
    "code_auto": ("rgbb", "linear", "auto"),
    "shift_code_auto": ("rgbb_shift", "linear", "auto"),
}


def _write(path: Path, data: Dict[str, Any]) -> None:
    from spatiallm_rgbb.atomic_io import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(data, indent=1))


def _max_change(before: Dict[str, Any], after: Dict[str, Any]) -> float:
    import torch

    return max((float((after[k].float() - v.float()).abs().max()) for k, v in before.items()
                if torch.is_floating_point(v) and v.numel()), default=0.0)


def code_effect(model, tokenizer, scenes: Sequence[Dict[str, Any]], variant: str) -> float:
    """How much the code moves the tokens: mean |tokens(true code) - tokens(all-black code)| over mean |tokens|,
    over ``scenes`` (eval mode; black is the unwrapped model's input)."""
    import torch
    from spatiallm_rgbb.bench import probe as P
    from spatiallm_rgbb.bench.prepare import HOST_COLUMNS

    capture = P.TokenCapture(model)
    ids = tokenizer("<|point_start|><|point_pad|><|point_end|>", add_special_tokens=False,
                    return_tensors="pt")["input_ids"]
    was_training = model.training
    model.eval()
    diff = scale = 0.0
    with torch.no_grad():
        for scene in scenes:
            black = dict(scene, rows=scene["rows"].clone())
            black["rows"][:, HOST_COLUMNS:] = 0
            a, _ = P._tokens(model, capture, ids, scene, variant)
            a = a.float().clone()
            b, _ = P._tokens(model, capture, ids, black, variant)
            diff += float((a - b.float()).abs().mean())
            scale += float(a.abs().mean())
    capture.remove()
    model.train(was_training)
    return diff / max(scale, 1e-12)


def start_code_effect(args: argparse.Namespace, seed: int, state) -> Dict[str, float]:
    """The linear code start's :func:`code_effect` (no shift, before training) through the seed's random encoder
    and through its pretrained one."""
    from spatiallm_rgbb.bench import probe as P

    tokenizer, _, test = _scenes(args)
    cfg = _bench_config(args, args.steps)
    out = {}
    for name, enc in (("random_encoder", None), ("pretrained_encoder", state)):
        model = P._probe_model("rgbb", tokenizer, cfg, seed, "linear", False, enc)
        out[name] = code_effect(model, tokenizer, test[:args.effect_scenes], "rgbb")
    return out


def pretrain(args: argparse.Namespace, seed: int):
    """The seed's pretrained encoder state (cached: ``runs/pretrain_seed<S>.pt`` + ``.json`` with its scores)."""
    import torch
    from spatiallm_rgbb.bench import probe as P

    pt, js = Path(args.out) / "runs" / f"pretrain_seed{seed}.pt", Path(args.out) / "runs" / f"pretrain_seed{seed}.json"
    if pt.is_file() and js.is_file():
        state, info = torch.load(pt), json.loads(js.read_text())
        if "code_effect_at_start" not in info:
            info["code_effect_at_start"] = start_code_effect(args, seed, state)
            _write(js, info)
        return state, info
    tokenizer, train, test = _scenes(args)
    cfg = _bench_config(args, args.pretrain_steps)
    training = P.ProbeTraining(host_lr=args.host_lr, head_lr=args.head_lr, keep_model=True)
    res = P.train_probe("raw", seed, train, test, tokenizer, cfg, training)
    state = {k: v.detach().clone() for k, v in res["model"].point_backbone.state_dict().items()}
    info = {"arm": "pretrain", "seed": seed, "scores": P.score_probe(res["per_scene"], test),
            "train_s": res["train_s"], "train_cpu_s": res["train_cpu_s"], "steps": args.pretrain_steps,
            "s_per_step": res["train_cpu_s"] / max(1, args.pretrain_steps), "final_loss": res["final_loss"]}
    pt.parent.mkdir(parents=True, exist_ok=True)
    tmp = pt.with_suffix(".pt.tmp")
    torch.save(state, tmp)
    os.replace(tmp, pt)
    info["code_effect_at_start"] = start_code_effect(args, seed, state)
    _write(js, info)
    print(f"[frozen_tower] pretrain seed {seed}: door AUC {info['scores']['door']['auc']:.3f} "
          f"({res['train_s']:.0f} s)", flush=True)
    return state, info


def run_arm(args: argparse.Namespace, arm: str, seed: int, state) -> Dict[str, Any]:
    """Train and score one (arm, seed) on the frozen pretrained encoder (cached: ``runs/<arm>_seed<S>.json``)."""
    path = Path(args.out) / "runs" / f"{arm}_seed{seed}.json"
    if path.is_file():
        return json.loads(path.read_text())
    from spatiallm_rgbb import get_plugin, is_wrapped
    from spatiallm_rgbb.bench import probe as P

    tokenizer, train, test = _scenes(args)
    cfg = _bench_config(args, args.steps)
    variant, init, train_code = ARMS[arm]
    training = P.ProbeTraining(host_lr=args.host_lr, head_lr=args.head_lr, plugin_lr=args.plugin_lr, code_init=init,
                               train_code_stem=train_code, encoder_state=state, freeze_encoder=True,
                               log_every=args.log_every, keep_model=True)
    res = P.train_probe(variant, seed, train, test, tokenizer, cfg, training)
    model, start = res["model"], res["start_state"]
    out = {"arm": arm, "seed": seed, "variant": variant, "code_init": init, "train_code_stem": train_code,
           "scores": P.score_probe(res["per_scene"], test), "train_s": res["train_s"],
           "train_cpu_s": res["train_cpu_s"], "steps": args.steps,
           "s_per_step": res["train_cpu_s"] / max(1, args.steps),
           "final_loss": res["final_loss"], "code_usage": res["code_usage"],
           "encoder_max_change": _max_change(state, model.point_backbone.state_dict()),
           "encoder_params_max_change": max((float((p.detach() - start["point_backbone"][n]).abs().max())
                                             for n, p in model.point_backbone.named_parameters()), default=0.0),
           "encoder_trainable": sum(p.numel() for p in model.point_backbone.parameters() if p.requires_grad)}
    if is_wrapped(model):
        w0 = start["plugin"]["code_stem.weight"]
        w1 = get_plugin(model).code_stem.weight.detach()
        out.update(code_stem_norm_start=float(w0.norm()), code_stem_norm_end=float(w1.norm()),
                   code_stem_max_change=float((w1 - w0).abs().max()),
                   code_stem_requires_grad=bool(get_plugin(model).code_stem.weight.requires_grad),
                   token_code_effect=code_effect(model, tokenizer, test[:args.effect_scenes], variant))
    _write(path, out)
    d = out["scores"]["door"]["auc"]
    print(f"[frozen_tower] {arm} seed {seed}: door AUC {d:.3f} window {out['scores']['window']['auc']:.3f} "
          f"furniture {out['scores']['furniture']['auc']:.3f}; {out['s_per_step']:.3f} CPU s/step", flush=True)
    return out


def run_seed(job) -> List[Dict[str, Any]]:
    """Every run of one seed: the pretrained encoder, then the arms."""
    args, seed = job
    import torch

    torch.set_num_threads(1)
    state, info = pretrain(args, seed)
    return [info] + [run_arm(args, arm, seed, state) for arm in args.arms]


def summarize(results: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """``{arm: {target: {auc_mean, auc_std, ap_mean, ap_std, auc, seeds}, s_per_step, code_stem_norm, ...}}``."""
    import numpy as np

    def ms(vals):
        vals = [v for v in vals if v is not None]
        return (float(np.mean(vals)) if vals else None), (float(np.std(vals, ddof=1)) if len(vals) > 1 else None)

    by_arm: Dict[str, List[Dict[str, Any]]] = {}
    for r in results:
        by_arm.setdefault(r["arm"], []).append(r)
    table: Dict[str, Any] = {}
    for arm, rs in by_arm.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        row: Dict[str, Any] = {"seeds": [r["seed"] for r in rs]}
        for t in TARGETS:
            auc, ap = [r["scores"][t]["auc"] for r in rs], [r["scores"][t]["ap"] for r in rs]
            (am, asd), (pm, psd) = ms(auc), ms(ap)
            row[t] = {"auc_mean": am, "auc_std": asd, "ap_mean": pm, "ap_std": psd, "auc": auc, "ap": ap}
        row["s_per_step"], row["s_per_step_std"] = ms([r.get("s_per_step") for r in rs])
        for key in ("code_stem_norm_start", "code_stem_norm_end", "code_stem_max_change", "encoder_params_max_change",
                    "token_code_effect"):
            row[key] = ms([r.get(key) for r in rs])[0]
        last = [r["code_usage"][-1] for r in rs if r.get("code_usage")]
        row["code_stem_share"] = ms([u.get("code_stem_share") for u in last])[0] if last else None
        if arm == "pretrain":
            for key in ("random_encoder", "pretrained_encoder"):
                row[f"code_effect_start_{key}"] = ms([r.get("code_effect_at_start", {}).get(key) for r in rs])[0]
        table[arm] = row
    return table


def paired(results: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """``{"<arm> - <against>": {target: {mean, std, diffs, seeds}}}``: per-seed AUC differences (seeds in both)."""
    import numpy as np

    auc = {(r["arm"], r["seed"]): r["scores"] for r in results}
    out: Dict[str, Any] = {}
    for arm, against in PAIRS:
        seeds = sorted(s for a, s in auc if a == arm and (against, s) in auc)
        if not seeds:
            continue
        row = {}
        for t in TARGETS:
            d = [auc[(arm, s)][t]["auc"] - auc[(against, s)][t]["auc"] for s in seeds
                 if auc[(arm, s)][t]["auc"] is not None and auc[(against, s)][t]["auc"] is not None]
            row[t] = {"mean": float(np.mean(d)) if d else None,
                      "std": float(np.std(d, ddof=1)) if len(d) > 1 else None, "diffs": d, "seeds": seeds}
        out[f"{arm} - {against}"] = row
    return out


def _fmt(x: Optional[float], nd: int = 3) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _sci(x: Optional[float]) -> str:
    return "–" if x is None else f"{x:.1e}"


def markdown(table: Dict[str, Any], meta: Dict[str, Any], pairs: Optional[Dict[str, Any]] = None) -> str:
    raw = table.get("raw", {}).get("s_per_step")
    lines = ["# Frozen pretrained encoder: fixed vs trained code columns", "",
             f"Command: `{meta['command']}`", "",
             f"Machine: {meta['machine']}; wall time {meta['wall_s'] / 60:.1f} min (this invocation; cached runs "
             f"are reused); seeds {meta['seeds']}; "
             f"{meta['train_scenes']} training / {meta['test_scenes']} held-out `reading` scenes with invisible "
             "openings (the door / window geometry is not in xyz: only the code carries it).", "",
             (f"Per seed the raw host's encoder and a linear head train jointly for {meta['pretrain_steps']} steps "
              f"(host lr {meta['host_lr']:g}, the probe's joint `raw` run: row `pretrain`); each arm then starts from "
              if meta["pretrain_steps"] else "No pretraining (`--pretrain_steps 0`): the encoder is the seed's random "
              "initialisation (row `pretrain`: an untrained head); each arm starts from ") +
             f"that encoder, frozen (no `point_backbone` parameter trains), and trains a fresh head for "
             f"{meta['steps']} steps (head lr {meta['head_lr']:g}; the plugin at {meta['plugin_lr']:g}). "
             "`code_*`: no shift; `shift_*`: the shift on, tokens read after it; `fixed` / `trained`: "
             "`train_code_stem` False / True, `auto`: \"auto\" (the package default); code start `linear` "
             "(uniform ±1/sqrt(base + 3)) except "
             "`code_zero_trained` (`zero`, the old default).", "",
             "Cells: held-out per-token AUC, mean ± seed std. `s/step`: CPU seconds per training step "
             "(process time, one thread, shared machine) and its ratio to `raw`; `|W_code|`: start → end norm; "
             "`share`: the code term's RMS over the stem pre-activation's at the end; `token effect`: mean "
             "|tokens(true code) − tokens(all-black code)| / mean |tokens| on held-out scenes after training "
             "(how much the code moves what the head reads).", "",
             "| arm | door AUC | window AUC | furniture AUC | door AP | s/step (× raw) | \\|W_code\\| | share | "
             "token effect |",
             "|---|---|---|---|---|---|---|---|---|"]
    for arm, row in table.items():
        cells = []
        for t in TARGETS:
            m, s = row[t]["auc_mean"], row[t]["auc_std"]
            cells.append(_fmt(m) + (f" ± {s:.3f}" if s is not None else ""))
        m, s = row["door"]["ap_mean"], row["door"]["ap_std"]
        cells.append(_fmt(m) + (f" ± {s:.3f}" if s is not None else ""))
        sps = row["s_per_step"]
        ratio = f" ({sps / raw:.2f}×)" if (raw and sps and arm != "pretrain") else ""
        norm = ("–" if row["code_stem_norm_start"] is None else
                f"{row['code_stem_norm_start']:.3f} → {row['code_stem_norm_end']:.3f}")
        lines.append(f"| {arm} | " + " | ".join(cells) + f" | {_fmt(sps)}{ratio} | {norm} | "
                     f"{_fmt(row['code_stem_share'])} | {_sci(row['token_code_effect'])} |")
    if pairs:
        lines += ["", "Paired AUC differences (same seed: same pretrained encoder and code start), mean ± std over "
                  "seeds, and the per-seed values:", "",
                  "| difference | door | window | furniture |", "|---|---|---|---|"]
        for name, row in pairs.items():
            cells = []
            for t in TARGETS:
                m, s = row[t]["mean"], row[t]["std"]
                cells.append("–" if m is None else f"{m:+.3f}" + (f" ± {s:.3f}" if s is not None else "") +
                             " (" + ", ".join(f"{d:+.3f}" for d in row[t]["diffs"]) + ")")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    pre = table.get("pretrain", {})
    if pre.get("code_effect_start_random_encoder") is not None:
        lines += ["", "Token effect of the `linear` code start (no shift, before any training) through the seed's "
                  f"random encoder: {_sci(pre['code_effect_start_random_encoder'])}; through its pretrained encoder: "
                  f"{_sci(pre['code_effect_start_pretrained_encoder'])} (mean over seeds"
                  + ("; no pretraining: the same encoder)." if not meta["pretrain_steps"] else ").")]
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_data_arguments(ap, Path("docs/bench/evidence/frozen_tower"), steps_help="training steps of each frozen-encoder arm")
    ap.add_argument("--pretrain_steps", type=int, default=250)
    ap.add_argument("--host_lr", type=float, default=3e-3, help="the pretraining run's encoder lr")
    ap.add_argument("--plugin_lr", type=float, default=1e-3)
    ap.add_argument("--arms", nargs="+", default=list(ARMS), choices=list(ARMS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--effect_scenes", type=int, default=10,
                    help="held-out scenes of the token code-effect reading (true vs all-black code)")
    ap.add_argument("--jobs", type=int, default=1, help="processes (one per seed)")
    args = ap.parse_args(argv)
    ensure_data(ap, args, _bench_config(args, args.steps))
    t0 = time.perf_counter()
    jobs = [(args, s) for s in args.seeds]
    if args.jobs > 1:
        with mp.get_context("spawn").Pool(min(args.jobs, len(jobs))) as pool:
            per_seed = pool.map(run_seed, jobs, chunksize=1)
    else:
        per_seed = [run_seed(j) for j in jobs]
    results = [r for rs in per_seed for r in rs]
    table, pairs = summarize(results), paired(results)
    meta = {"command": "python benchmarks/frozen_tower_code.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": machine_line(),
            "wall_s": time.perf_counter() - t0, "steps": args.steps, "pretrain_steps": args.pretrain_steps,
            "host_lr": args.host_lr, "head_lr": args.head_lr, "plugin_lr": args.plugin_lr,
            "train_scenes": args.train_scenes, "test_scenes": args.test_scenes, "seeds": args.seeds}
    args.out.mkdir(parents=True, exist_ok=True)
    _write(args.out / "frozen_tower_code.json", {"meta": meta, "table": table, "paired": pairs,
                                                 "runs": {f"{r['arm']}/seed{r['seed']}": r for r in results}})
    from spatiallm_rgbb.atomic_io import atomic_write_text

    atomic_write_text(args.out / "frozen_tower_code.md", markdown(table, meta, pairs))
    print(markdown(table, meta, pairs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
