"""The command line: the plan of units, one worker process per encoder (malloc counter preloaded on CPU), the
incremental partial file, the final JSON and text report."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from overhead_bench import MALLOC_SHIM_ENV, build_malloc_shim, machine_info

from .constants import (
    DEFAULT_EXTRA_VARIANTS, DEFAULT_POINTS, DEFAULT_TOKENS, DESCRIPTION, ENCODERS, QWEN2_VOCAB, RECIPES, REPO,
    SCHEMA, SCRIPT, SIZES,
)
from .report import assemble, evaluate_goals, summary_lines
from .units import append_line, read_lines, run_units, unit_id

SECTIONS = ("infer", "cli", "train")


def _list(text: str, allowed: Optional[Sequence[str]], what: str) -> List[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in items if allowed is not None and x not in allowed]
    if bad:
        raise SystemExit(f"--{what}: expected a comma list from {list(allowed)}, got {text!r}")
    return items


def parse_args(argv: Optional[Sequence[str]] = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=DESCRIPTION, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--size", default="spatiallm1.1", choices=SIZES, help="host widths (tiny: seconds, for tests)")
    p.add_argument("--sections", default=",".join(SECTIONS), help="what to measure: infer (model-level generate), "
                   "cli (spatiallm-rgbb infer on a folder), train (the Trainer step per recipe)")
    p.add_argument("--encoders", default=",".join(ENCODERS), help="point encoders of the inference units")
    p.add_argument("--train-encoders", default="sonata", help="point encoders of the training units")
    p.add_argument("--cli-encoders", default="sonata", help="point encoders of the infer-command units")
    p.add_argument("--tokens", default=",".join(map(str, DEFAULT_TOKENS)),
                   help="forced answer lengths (new tokens), one unit each, in this order")
    p.add_argument("--utonia-tokens", default=None, help="token counts of the Utonia units (default: --tokens)")
    p.add_argument("--points", type=int, default=DEFAULT_POINTS, help="scene points of the inference units")
    p.add_argument("--train-points", type=int, default=DEFAULT_POINTS, help="scene points of the frozen-encoder "
                   "recipes' steps")
    p.add_argument("--full-points", type=int, default=10_000, help="scene points of the full fine-tune's steps "
                   "(its activations and AdamW state over every weight: 50k does not fit a shared 23 GiB machine)")
    p.add_argument("--recipes", default=",".join(RECIPES))
    p.add_argument("--no-extra-variants", action="store_true", help="time only unwrapped and the defaults (no "
                   "cheaper-path rows: " + ", ".join(f"{r}: {'/'.join(v)}" for r, v in DEFAULT_EXTRA_VARIANTS.items()) + ")")
    p.add_argument("--repeats", type=int, default=2, help="paired repeats of the inference units (ABBA order)")
    p.add_argument("--train-repeats", type=int, default=2, help="paired repeats of the training units")
    p.add_argument("--cli-repeats", type=int, default=1, help="paired repeats of the infer-command units")
    p.add_argument("--cli-scenes", type=int, default=2, help="scenes in the infer command's folder")
    p.add_argument("--cli-tokens", type=int, default=None, help="forced new tokens of the infer command "
                   "(default: the first of --tokens)")
    p.add_argument("--vocab", type=int, default=None, help=f"vocabulary of the embedding / LM head (Qwen2: "
                   f"{QWEN2_VOCAB}; default: the reference tokenizer's 600)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="cuda: CUDA events, "
                   "max_memory_allocated, the LLM in bf16 for inference and bf16 autocast for training")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1: CPU time counts the work)")
    p.add_argument("--learning-rate", type=float, default=5e-5, help="the Trainer's learning_rate (the plugin "
                   "group's lr follows the plugin's default)")
    p.add_argument("--deadline-min", type=float, default=None, help="start no repeat after this many minutes; what "
                   "was measured is kept (marked partial)")
    p.add_argument("--out", default=str(REPO / "docs" / "perf" / "end_to_end.json"))
    p.add_argument("--partial", default=None, help="the incremental JSONL file (default: --out with .partial.jsonl); "
                   "with --assemble a comma list of them, merged")
    p.add_argument("--resume", action="store_true", help="keep the partial file's finished units, run the rest")
    p.add_argument("--assemble", action="store_true", help="only rebuild --out (and .txt) from the partial file")
    p.add_argument("--note", default="", help="free text stored in the JSON (e.g. how loaded the machine was)")
    p.add_argument("--min-available-gib", type=float, default=1.5, help="stop a worker when the machine's available "
                   "memory falls below this (a shared machine: before the OOM killer picks someone's process); 0: off")
    p.add_argument("--no-malloc-shim", action="store_true", help="CPU peak from the resident set only")
    p.add_argument("--in-process", action="store_true", help="run the workers in this process (tests)")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if min(args.repeats, args.train_repeats, args.cli_repeats, args.cli_scenes, args.threads) < 1:
        raise SystemExit("--repeats, --train-repeats, --cli-repeats, --cli-scenes and --threads must be >= 1")
    return args


def plan_units(args: argparse.Namespace) -> Dict[str, List[Dict[str, Any]]]:
    """Encoder -> its units in run order: inference (first token count), the recipes, the command, the rest."""
    sections = _list(args.sections, SECTIONS, "sections")
    tokens = [int(t) for t in _list(args.tokens, None, "tokens")]
    if not tokens or min(tokens) < 1:
        raise SystemExit("--tokens: expected positive token counts")
    u_tokens = [int(t) for t in _list(args.utonia_tokens, None, "utonia-tokens")] if args.utonia_tokens else tokens
    out: Dict[str, List[Dict[str, Any]]] = {}
    for enc in _list(args.encoders, ENCODERS, "encoders") if "infer" in sections else []:
        for t in (u_tokens if enc == "utonia" else tokens):
            out.setdefault(enc, []).append({"kind": "infer", "encoder": enc, "tokens": t, "checkpoints": tokens,
                                            "points": args.points, "repeats": args.repeats})
    first = {enc: units[:1] for enc, units in out.items()}
    rest = {enc: units[1:] for enc, units in out.items()}
    train: Dict[str, List[Dict[str, Any]]] = {}
    for enc in _list(args.train_encoders, ENCODERS, "train-encoders") if "train" in sections else []:
        for recipe in _list(args.recipes, RECIPES, "recipes"):
            extra = [] if args.no_extra_variants else list(DEFAULT_EXTRA_VARIANTS[recipe])
            train.setdefault(enc, []).append({
                "kind": "train", "encoder": enc, "recipe": recipe, "variants": ["unwrapped", "auto", *extra],
                "points": args.full_points if recipe == "full" else args.train_points, "repeats": args.train_repeats})
    cli: Dict[str, List[Dict[str, Any]]] = {}
    for enc in _list(args.cli_encoders, ENCODERS, "cli-encoders") if "cli" in sections else []:
        cli[enc] = [{"kind": "cli", "encoder": enc, "tokens": args.cli_tokens or tokens[0], "points": args.points,
                     "seeds": list(range(6, 6 + args.cli_scenes)), "repeats": args.cli_repeats}]
    plan: Dict[str, List[Dict[str, Any]]] = {}
    for enc in ENCODERS:
        units = first.get(enc, []) + train.get(enc, []) + cli.get(enc, []) + rest.get(enc, [])
        if units:
            plan[enc] = units
    return plan


def worker_kwargs(args: argparse.Namespace, encoder: str, units: List[Dict[str, Any]], partial: Path,
                  deadline: Optional[float]) -> Dict[str, Any]:
    return dict(size=args.size, encoder=encoder, units=units, partial=str(partial), device=args.device,
                threads=args.threads, vocab_size=args.vocab,
                dtype="bfloat16" if args.device == "cuda" else "float32", deadline=deadline,
                learning_rate=args.learning_rate, min_available_gib=args.min_available_gib)


def run_worker_subprocess(kwargs: Dict[str, Any], malloc_shim: Optional[Path]) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": str(kwargs["threads"]), "MKL_NUM_THREADS": str(kwargs["threads"]),
           "TOKENIZERS_PARALLELISM": "false"}
    if malloc_shim is not None:
        env["LD_PRELOAD"] = " ".join([str(malloc_shim), *([env["LD_PRELOAD"]] if env.get("LD_PRELOAD") else [])])
        env[MALLOC_SHIM_ENV] = str(malloc_shim)
    proc = subprocess.run([sys.executable, str(SCRIPT), "--worker", json.dumps(kwargs)], env=env)
    if proc.returncode != 0:  # what it measured is in the partial file; the report says what is missing
        print(f"end-to-end worker for {kwargs['encoder']} failed (exit {proc.returncode}); its finished units and "
              "repeats are kept", flush=True)


def _defaults() -> Dict[str, Any]:
    from spatiallm_rgbb import RGBBConfig

    out: Dict[str, Any] = {"rgbb_config": RGBBConfig().to_dict()}
    try:
        out["main_commit"] = subprocess.run(["git", "-C", str(REPO), "log", "-1", "--format=%h %s"],
                                            capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def widths(args: argparse.Namespace) -> Dict[str, Any]:
    from spatiallm_rgbb.models.reference import LLM_CONFIGS, POINT_CONFIGS

    return {"host": args.size, "llm": {**LLM_CONFIGS[args.size], "vocab_size": args.vocab or 600},
            "sonata": POINT_CONFIGS[args.size],
            "utonia": "utonia_like_base (SpatialLM1.1 Sonata widths)" if args.size == "spatiallm1.1" else "utonia_like_tiny",
            "points": {"infer": args.points, "train_frozen_recipes": args.train_points, "train_full": args.full_points},
            "llm_dtype": "bfloat16 (inference), bf16 autocast (training)" if args.device == "cuda" else "float32"}


def _runs(lines: List[Dict[str, Any]], partials: Sequence[Path]) -> List[Dict[str, Any]]:
    """The invocations behind the partial lines: their header (command, machine, settings) and end lines; for a
    partial file without headers (written before they existed), the report written beside it."""
    runs: Dict[str, Dict[str, Any]] = {}
    for line in lines:
        if "run" in line:
            runs[line["run"]["started"]] = dict(line["run"])
        elif "run_end" in line and line["run_end"]["started"] in runs:
            runs[line["run_end"]["started"]].update(line["run_end"])
    for part in partials:
        own = read_lines(part)
        if any("run" in x for x in own):
            continue
        beside = Path(str(part).replace(".partial.jsonl", ".json"))
        if not beside.is_file():
            continue
        old = json.loads(beside.read_text())
        kinds = {x["unit"]["kind"] for x in own if "unit" in x}
        repeats = {k: v for k, v in (old.get("repeats") or {}).items() if k.split("_")[0] in kinds}
        runs[str(beside)] = {"command": old.get("command"), "note": old.get("note"), "machine": old.get("machine"),
                             "repeats": repeats, "elapsed_s": old.get("elapsed_s"), "started": str(beside),
                             "units": sorted({x["id"] for x in own if "unit" in x})}
    return sorted(runs.values(), key=lambda r: ((r.get("machine") or {}).get("load_average_at_start") is None,
                                                str(r.get("started"))))


def _points(body: Dict[str, Any]) -> Dict[str, Any]:
    """The scene points of what was measured: per inference token count, per recipe, the infer command."""
    out: Dict[str, Any] = {}
    for uid, x in body["unit_summaries"].items():
        u = x["unit"]
        key = {"infer": "infer", "cli": "infer_command", "train": "train"}[u["kind"]]
        name = u.get("recipe") or f"{u['encoder']}/{u['tokens']}"
        out.setdefault(key, {})[name] = u["points"]
    return out


def write_report(args: argparse.Namespace, lines: List[Dict[str, Any]], runs: List[Dict[str, Any]],
                 command: str, elapsed: Optional[float]) -> Dict[str, Any]:
    import torch

    body = assemble([x for x in lines if "unit" in x])
    device = args.device
    if device == "cuda" and torch.cuda.is_available():
        device = f"cuda: {torch.cuda.get_device_name(0)}"
    machine = dict(runs[0]["machine"]) if runs and runs[0].get("machine") else machine_info(args.threads, args.device)
    loads = [x for r in runs for x in ((r.get("machine") or {}).get("load_average_at_start"),
                                       r.get("load_average_at_end") or (r.get("machine") or {}).get("load_average_at_end")) if x]
    if loads:
        machine["load_average_1min_range"] = [min(x[0] for x in loads), max(x[0] for x in loads)]
    repeats: Dict[str, Any] = {}
    for r in runs or [{"repeats": {"infer": args.repeats, "train": args.train_repeats, "cli": args.cli_repeats,
                                   "cli_scenes": args.cli_scenes}}]:
        for k, v in (r.get("repeats") or {}).items():
            repeats.setdefault(k, set()).add(v)
    repeats = {k: (min(v) if len(v) == 1 else sorted(v)) for k, v in repeats.items()}
    report = {
        "schema": SCHEMA, "command": command, "note": args.note or "; ".join(dict.fromkeys(
            r.get("note") for r in runs if r.get("note"))),
        "device": device, "time_basis": "cuda_events" if args.device == "cuda" else
        ("process_cpu_time (1 torch thread)" if args.threads == 1 else "process_cpu_time"),
        "widths": {**widths(args), "points": _points(body)}, "repeats": repeats,
        "machine": machine, "runs": runs, "defaults": _defaults(), **body, "elapsed_s": elapsed,
    }
    report["goals"] = evaluate_goals(report, args.device)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    out.with_suffix(".txt").write_text("\n".join(summary_lines(report)) + "\n")
    return report


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parse_args(argv)
    if args.worker:
        kwargs = json.loads(args.worker)
        run_units(**kwargs, log=lambda m: print(m, flush=True))
        return 0
    out = Path(args.out)
    partials = [Path(x) for x in args.partial.split(",")] if args.partial else [out.with_suffix(".partial.jsonl")]
    command = " ".join(["python", "benchmarks/end_to_end.py", *(sys.argv[1:] if argv is None else list(argv))])
    if args.assemble:
        lines = [x for part in partials for x in read_lines(part)]
        report = write_report(args, lines, _runs(lines, partials), command, None)
        print("\n".join(summary_lines(report)))
        return 0
    partial = partials[0]
    if partial.exists() and not args.resume:
        partial.unlink()
    done = {x["id"] for x in read_lines(partial) if "unit" in x and not x.get("progress") and not x.get("skipped")}
    plan = {enc: [u for u in units if unit_id(u) not in done] for enc, units in plan_units(args).items()}
    plan = {enc: units for enc, units in plan.items() if units}
    if not plan:  # --resume with every unit finished: only the report is rebuilt
        print("every unit of the plan is in the partial file already; rebuilding the report", flush=True)
        lines = read_lines(partial)
        report = write_report(args, lines, _runs(lines, [partial]), command, None)
        print("\n".join(summary_lines(report)))
        return 0
    t0 = time.perf_counter()
    machine = machine_info(args.threads, args.device)
    deadline = time.time() + 60 * args.deadline_min if args.deadline_min else None
    shim = build_malloc_shim() if args.device == "cpu" and not args.no_malloc_shim and not args.in_process else None
    machine["malloc_shim"] = str(shim) if shim else None
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    sections = _list(args.sections, SECTIONS, "sections")
    append_line(partial, {"run": {"started": started, "command": command, "note": args.note, "machine": machine,
                                  "widths": widths(args), "units": [unit_id(u) for us in plan.values() for u in us],
                                  "repeats": {k: v for k, v in (("infer", args.repeats), ("train", args.train_repeats),
                                                                ("cli", args.cli_repeats), ("cli_scenes", args.cli_scenes))
                                              if k.split("_")[0] in sections}}})
    for enc, units in plan.items():
        print(f"[{enc}] units: {', '.join(unit_id(u) for u in units)}", flush=True)
        kwargs = worker_kwargs(args, enc, units, partial, deadline)
        if args.in_process:
            run_units(**{**kwargs, "min_available_gib": 0.0}, log=lambda m: print(m, flush=True))
        else:
            run_worker_subprocess(kwargs, shim)
    append_line(partial, {"run_end": {"started": started, "load_average_at_end": list(os.getloadavg()),
                                      "elapsed_s": time.perf_counter() - t0}})
    lines = read_lines(partial)
    report = write_report(args, lines, _runs(lines, [partial]), command, time.perf_counter() - t0)
    print("\n".join(summary_lines(report)))
    print(f"\nwrote {out} and {out.with_suffix('.txt')} in {(time.perf_counter() - t0) / 60:.1f} min")
    return 0
