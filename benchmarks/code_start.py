#!/usr/bin/env python
"""How should the stem's code columns start, and at what learning rate should the plugin train? (no LLM)

The joint mechanism probe (``spatiallm_rgbb.bench.probe``: encoder + plugin + a linear per-token read-out of door /
window / furniture, trained together on ``reading`` scenes with invisible openings) run over a grid:

* host learning rates (the encoder's): the bench's 3e-3, SpatialLM's adapter-style 1e-4 and full fine-tune 1e-5;
* arms: ``raw`` (no code), and ``rgbb`` (code columns, no shift) for each code start (``zero``, ``matched``,
  ``linear``: see ``RGBBConfig.code_init``) x
  plugin learning rate (``shared``: the host's; or an absolute one, e.g. 1e-3);
* the read-out head always trains at ``--head_lr`` (it stands for whatever consumes the tokens).

Per run: door / window / furniture AUC on held-out scenes, and the ``W_code`` norm and the code term's share of the
stem pre-activation every ``--log_every`` steps. Runs are cached under ``OUT/runs/`` (resumable; a finished run is
reused). Writes ``OUT/code_start.json`` and ``OUT/code_start.md``::

    python benchmarks/code_start.py --data DATA --out docs/bench/evidence/code_start --jobs 2

DATA: a ``reading`` scene folder with invisible openings (``--generate`` writes one: 240 scenes, 4 s).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

READING_P4 = {"stride": [2, 2, 2], "enc_depths": [1, 1, 1, 1], "enc_channels": [16, 32, 64, 64],
              "enc_num_head": [1, 2, 4, 4], "enc_patch_size": [64, 64, 64, 64]}
TARGETS = ("door", "window", "furniture")


def _bench_config(args: argparse.Namespace, steps: Optional[int] = None):
    """The probe's BenchConfig over the ``reading`` scenes of ``--data`` (``steps``: default ``--steps``)."""
    from spatiallm_rgbb.bench.config import BenchConfig

    return BenchConfig(out_dir=str(args.out), data_dir=str(args.data), n_scenes=args.scenes, scene_preset="reading",
                       scene_overrides={"invisible_openings": True}, point_overrides=READING_P4,
                       probe_steps=args.steps if steps is None else steps, probe_train_scenes=args.train_scenes,
                       probe_test_scenes=args.test_scenes, threads=1)


def add_data_arguments(ap: argparse.ArgumentParser, out: Path, steps_help: Optional[str] = None) -> None:
    """The flags every joint-probe script over the ``reading`` scenes shares (this sweep, frozen_tower_code.py,
    prototype_grad_probe.py): the data, the output folder, the budget, the head's lr, the code-usage interval."""
    ap.add_argument("--data", type=Path, required=True, help="reading scene folder (invisible openings)")
    ap.add_argument("--out", type=Path, default=out)
    ap.add_argument("--generate", action="store_true", help="write the scene folder first if it is missing")
    ap.add_argument("--scenes", type=int, default=240)
    ap.add_argument("--steps", type=int, default=250, help=steps_help)
    ap.add_argument("--head_lr", type=float, default=3e-3)
    ap.add_argument("--train_scenes", type=int, default=60)
    ap.add_argument("--test_scenes", type=int, default=30)
    ap.add_argument("--log_every", type=int, default=50)


def ensure_data(ap: argparse.ArgumentParser, args: argparse.Namespace, cfg) -> None:
    """``--generate``: write the scene folder (``cfg``'s) if it is missing; refuse a ``--data`` without split.csv."""
    if args.generate and not (args.data / "split.csv").is_file():
        from spatiallm_rgbb.bench.prepare import prepare_data

        prepare_data(cfg)
    if not (args.data / "split.csv").is_file():
        ap.error(f"--data {args.data}: no split.csv there (pass --generate to write the scenes)")


def machine_line() -> str:
    """The machine as the reports name it."""
    return f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}, shared load"


def plan(args: argparse.Namespace) -> List[Dict[str, Any]]:
    """Every (host lr, arm, seed) of the grid, as dicts naming the run."""
    runs = []
    for lr in args.host_lrs:
        for seed in args.seeds:
            runs.append({"host_lr": lr, "arm": "raw", "variant": "raw", "code_init": "zero", "plugin_lr": None,
                         "seed": seed})
            for init in args.inits:
                for plr in args.plugin_lrs:
                    value = None if plr == "shared" else float(plr)
                    runs.append({"host_lr": lr, "arm": f"{init}/{plr}", "variant": "rgbb", "code_init": init,
                                 "plugin_lr": value if value is not None else lr, "seed": seed})
    for r in runs:
        r["name"] = f"lr{r['host_lr']:g}_{r['arm'].replace('/', '_')}_seed{r['seed']}"
    if args.only:
        wanted = {tuple(x.split(":", 1)) for x in args.only}
        runs = [r for r in runs if (f"{r['host_lr']:g}", r["arm"]) in wanted]
    return runs


_SCENES: Dict[str, Any] = {}


def _scenes(args: argparse.Namespace):
    if "train" not in _SCENES:
        from spatiallm_rgbb.bench import probe as P
        from spatiallm_rgbb.bench.prepare import prepare_tokenizer, split_records

        cfg = _bench_config(args)
        _SCENES["tokenizer"] = prepare_tokenizer(Path(args.out))
        _SCENES["train"] = P.probe_scenes(split_records(Path(args.data), "train", args.train_scenes), cfg, "train")
        _SCENES["test"] = P.probe_scenes(split_records(Path(args.data), "test", args.test_scenes), cfg, "test")
    return _SCENES["tokenizer"], _SCENES["train"], _SCENES["test"]


def run_one(job: Tuple[argparse.Namespace, Dict[str, Any]]) -> Dict[str, Any]:
    """Train and score one run (cached in ``OUT/runs/<name>.json``)."""
    args, run = job
    path = Path(args.out) / "runs" / f"{run['name']}.json"
    if path.is_file():
        return json.loads(path.read_text())
    import torch
    from spatiallm_rgbb.atomic_io import atomic_write_text
    from spatiallm_rgbb.bench import probe as P

    torch.set_num_threads(1)
    tokenizer, train, test = _scenes(args)
    cfg = _bench_config(args)
    training = P.ProbeTraining(host_lr=run["host_lr"], head_lr=args.head_lr, plugin_lr=run["plugin_lr"],
                               code_init=run["code_init"], log_every=args.log_every)
    res = P.train_probe(run["variant"], run["seed"], train, test, tokenizer, cfg, training)
    scores = P.score_probe(res["per_scene"], test)
    out = {**run, "scores": scores, "train_s": res["train_s"], "final_loss": res["final_loss"],
           "code_usage": res["code_usage"], "steps": args.steps}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=1))
    print(f"[code_start] {run['name']}: door AUC {scores['door']['auc']:.3f} furniture "
          f"{scores['furniture']['auc']:.3f} ({res['train_s']:.0f} s)", flush=True)
    return out


def summarize(results: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """``{host_lr: {arm: {target: {auc_mean, auc_std, seeds}, code_stem_norm, code_stem_share}}}``."""
    import numpy as np

    out: Dict[str, Any] = {}
    for r in results:
        out.setdefault(f"{r['host_lr']:g}", {}).setdefault(r["arm"], []).append(r)
    table: Dict[str, Any] = {}
    for lr, arms in out.items():
        table[lr] = {}
        for arm, rs in arms.items():
            row: Dict[str, Any] = {}
            for t in TARGETS:
                vals = [x["scores"][t]["auc"] for x in rs if x["scores"][t]["auc"] is not None]
                row[t] = {"auc_mean": float(np.mean(vals)) if vals else None,
                          "auc_std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
                          "seeds": [x["seed"] for x in rs]}
            last = [x["code_usage"][-1] for x in rs if x.get("code_usage")]
            for key in ("code_stem_norm", "code_stem_share"):
                row[key] = float(np.mean([u[key] for u in last])) if last else None
            row["curve"] = rs[0].get("code_usage", [])
            table[lr][arm] = row
    return table


def _fmt(x: Optional[float], nd: int = 3) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def markdown(table: Dict[str, Any], meta: Dict[str, Any]) -> str:
    lines = ["# Code start and plugin learning rate: the joint probe", "",
             f"Command: `{meta['command']}`", "",
             f"Machine: {meta['machine']}; wall time {meta['wall_s'] / 60:.1f} min; {meta['steps']} steps per run, "
             f"head lr {meta['head_lr']:g}, {meta['train_scenes']} training / {meta['test_scenes']} held-out "
             "`reading` scenes with invisible openings (the door / window geometry is not in xyz: only the code "
             "carries it).", "",
             "Arms: `raw` (no code); `<start>/<plugin lr>`: the code columns start at `zero`, `matched` (uniform, "
             "the RMS of the stem's own columns) or `linear` (uniform in ±1/sqrt(base + 3), torch's Linear init "
             "of a widened stem), the plugin trains at the host's lr (`shared`) or its own. "
             "Cells: held-out per-token AUC (mean ± seed std where several seeds); `|W_code|` and `share` (the code "
             "term's RMS over the stem pre-activation's, over coloured points) at the end of training.", "",
             "| host lr | arm | door AUC | window AUC | furniture AUC | W_code norm | code share |",
             "|---|---|---|---|---|---|---|"]
    for lr, arms in table.items():
        for arm, row in arms.items():
            cells = []
            for t in TARGETS:
                m, s = row[t]["auc_mean"], row[t]["auc_std"]
                cells.append(_fmt(m) + (f" ± {s:.3f}" if s is not None else ""))
            lines.append(f"| {lr} | {arm} | " + " | ".join(cells) +
                         f" | {_fmt(row['code_stem_norm'])} | {_fmt(row['code_stem_share'])} |")
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_data_arguments(ap, Path("docs/bench/evidence/code_start"))
    ap.add_argument("--host_lrs", type=float, nargs="+", default=[3e-3, 1e-4, 1e-5])
    ap.add_argument("--inits", nargs="+", default=["zero", "matched", "linear"], choices=["zero", "matched", "linear"])
    ap.add_argument("--plugin_lrs", nargs="+", default=["shared", "1e-3"],
                    help="'shared' (the host's lr) or absolute learning rates of the plugin group")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--only", nargs="+", metavar="LR:ARM",
                    help="run only these cells of the grid, e.g. 1e-05:linear/1e-3 3e-3:raw (LR as printed, %%g)")
    args = ap.parse_args(argv)
    for p in args.plugin_lrs:
        if p != "shared":
            try:
                float(p)
            except ValueError:
                ap.error(f"--plugin_lrs: expected 'shared' or a number, got {p!r}")
    ensure_data(ap, args, _bench_config(args))
    t0 = time.perf_counter()
    runs = plan(args)
    jobs = [(args, r) for r in runs]
    if args.jobs > 1:
        with mp.get_context("spawn").Pool(args.jobs) as pool:
            results = pool.map(run_one, jobs, chunksize=1)
    else:
        results = [run_one(j) for j in jobs]
    table = summarize(results)
    meta = {"command": "python benchmarks/code_start.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": machine_line(),
            "wall_s": time.perf_counter() - t0, "steps": args.steps, "head_lr": args.head_lr,
            "train_scenes": args.train_scenes, "test_scenes": args.test_scenes, "seeds": args.seeds}
    from spatiallm_rgbb.atomic_io import atomic_write_text

    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "code_start.json", json.dumps({"meta": meta, "table": table}, indent=1))
    atomic_write_text(args.out / "code_start.md", markdown(table, meta))
    print(markdown(table, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
