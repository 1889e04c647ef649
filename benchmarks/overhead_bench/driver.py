"""The command line: argument parsing into a :class:`Plan`, one worker process per case, the report files."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch

from .cases import parse_plan, run_case, default_variants
from .constants import (
    DEFAULT_BUDGETS,
    DEFAULT_PLANS,
    DEFAULT_SCENE_SEED,
    DESCRIPTION,
    ENCODERS,
    HOSTS,
    OPS,
    QUICK_PLANS,
    REPO,
    SCHEMA,
    SCRIPT,
)
from .memory import MALLOC_SHIM_ENV, build_malloc_shim
from .report import machine_info, plot, summary_lines
from .targets import evaluate_targets


@dataclass
class Plan:
    """What one invocation runs: per case (host, encoder) an op -> point counts plan and the run settings."""

    cases: List[Tuple[str, str]]
    plans: Dict[str, Dict[str, List[int]]]
    repeats: Dict[str, int]
    warmup: Dict[str, int]
    budgets: Dict[str, List[int]]
    separate: Dict[str, bool]
    nograd: Dict[str, bool]
    codefrozen: bool = False
    big_vocab: Optional[int] = None
    threads: int = 1
    device: str = "cpu"
    scene_seed: int = DEFAULT_SCENE_SEED
    case_warmup: bool = True

    def case_plan(self, host: str, encoder: str) -> Dict[str, List[int]]:
        """The most specific plan: ``host/encoder``, else ``host``."""
        return self.plans.get(f"{host}/{encoder}", self.plans.get(host, {}))


def _ints(text: str) -> List[int]:
    return [int(float(x)) for x in text.split(",") if x.strip()]


def _names(text: str, allowed: Sequence[str], what: str) -> List[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in names if x not in allowed]
    if bad or not names:
        raise SystemExit(f"--{what}: expected a comma list from {list(allowed)}, got {text!r}")
    return names


PLAN_HELP = (
    "KEY:SPEC with KEY a host ('tiny', 'spatiallm1.1') or host/encoder and SPEC 'op=N,N;op=N' (ops: "
    + ", ".join(OPS) + "); an empty SPEC skips the case; repeatable; default: "
    + "  ".join(f"{k}:{v}" for k, v in DEFAULT_PLANS.items())
)


def parse_args(argv: Optional[Sequence[str]] = None) -> Tuple[argparse.Namespace, Plan]:
    p = argparse.ArgumentParser(description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="minutes instead of tens of minutes: "
                   + "  ".join(f"{k}:{v or '(skip)'}" for k, v in QUICK_PLANS.items()) + "; 2 / 1 repeats")
    p.add_argument("--hosts", default=",".join(HOSTS))
    p.add_argument("--encoders", default=",".join(ENCODERS))
    p.add_argument("--plan", action="append", default=[], metavar="KEY:SPEC", help=PLAN_HELP)
    p.add_argument("--repeats", type=int, default=3, help="measured repeats per (N, op), tiny host (default 3)")
    p.add_argument("--big-repeats", type=int, default=2, help="the same, SpatialLM1.1 host (default 2)")
    p.add_argument("--warmup", type=int, default=1, help="discarded repeats before the first op of each point "
                   "count, tiny host (default 1)")
    p.add_argument("--big-warmup", type=int, default=0, help="the same, SpatialLM1.1 host (default 0; its runs are "
                   "long enough for first-touch costs to vanish in them)")
    p.add_argument("--no-case-warmup", action="store_true", help="skip the per-case warm-up (each prefill variant "
                   "once on the smallest input)")
    p.add_argument("--budgets", default=",".join(map(str, DEFAULT_BUDGETS["tiny"])),
                   help="prototype_point_budget values of the approximate variants approx@B, tiny host")
    p.add_argument("--big-budgets", default=",".join(map(str, DEFAULT_BUDGETS["spatiallm1.1"])),
                   help="the same, SpatialLM1.1 host")
    p.add_argument("--big-separate", action="store_true", help="also time 'separate' on the SpatialLM1.1 host")
    p.add_argument("--big-nograd", action="store_true", help="also time 'nograd' (train_full) on the SpatialLM1.1 host")
    p.add_argument("--no-codefrozen", action="store_true", help="skip the 'codefrozen' variant of train_frozen")
    p.add_argument("--big-vocab", type=int, default=None, help="vocabulary of the SpatialLM1.1 host's embedding and "
                   "LM head (Qwen2: 151936; default: the reference tokenizer's 600)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: on a shared CPU more "
                   "threads than free cores make runs several times slower and noisier)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--scene-seed", type=int, default=DEFAULT_SCENE_SEED)
    p.add_argument("--out", default=str(REPO / "docs" / "perf" / "overhead.json"))
    p.add_argument("--png", default=None, help="plot path (default: --out with .png)")
    p.add_argument("--note", default="", help="free text stored in the JSON (e.g. 'CPU shared with another job')")
    p.add_argument("--no-malloc-shim", action="store_true", help="CPU peak memory from the resident set only (default: "
                   "also compile and preload a malloc counter into the workers and report peak live bytes)")
    p.add_argument("--in-process", action="store_true", help="run the cases in this process (default: one fresh "
                   "worker process per (host, encoder))")
    p.add_argument("--replot", default=None, metavar="JSON", help="re-evaluate the targets of a finished run's JSON "
                   "(rewritten in place) and redraw its PNG and text summary next to it; runs nothing")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    hosts = _names(args.hosts, HOSTS, "hosts")
    encoders = _names(args.encoders, ENCODERS, "encoders")
    specs = dict(QUICK_PLANS if args.quick else DEFAULT_PLANS)
    for item in args.plan:
        key, sep, spec = item.partition(":")
        if not sep or key.split("/")[0] not in HOSTS or ("/" in key and key.split("/", 1)[1] not in ENCODERS):
            raise SystemExit(f"--plan: expected KEY:SPEC with KEY in {list(HOSTS)} or host/encoder, got {item!r}")
        specs[key] = spec
        if "/" not in key:  # a host-wide plan replaces that host's per-encoder defaults
            for k in [k for k in specs if k.startswith(key + "/") and k not in [i.partition(':')[0] for i in args.plan]]:
                del specs[k]
    try:
        plans = {k: parse_plan(v) for k, v in specs.items()}
    except ValueError as e:
        raise SystemExit(f"--plan: {e}") from None
    repeats = {"tiny": args.repeats, "spatiallm1.1": args.big_repeats}
    if args.quick:
        repeats = {"tiny": 2, "spatiallm1.1": 1}
    if min(repeats.values()) < 1 or min(args.warmup, args.big_warmup) < 0 or args.threads < 1:
        raise SystemExit("--repeats / --big-repeats must be >= 1, --warmup / --big-warmup >= 0, --threads >= 1")
    plan = Plan(
        cases=[(h, e) for h in hosts for e in encoders],
        plans=plans,
        repeats=repeats,
        warmup={"tiny": args.warmup, "spatiallm1.1": args.big_warmup},
        budgets={"tiny": _ints(args.budgets), "spatiallm1.1": _ints(args.big_budgets)},
        separate={"tiny": True, "spatiallm1.1": bool(args.big_separate)},
        nograd={"tiny": True, "spatiallm1.1": bool(args.big_nograd)},
        threads=args.threads, device=args.device, scene_seed=args.scene_seed, case_warmup=not args.no_case_warmup,
        codefrozen=not args.no_codefrozen, big_vocab=args.big_vocab,
    )
    return args, plan


def case_kwargs(plan: Plan, host: str, encoder: str) -> Dict[str, Any]:
    """The keyword arguments of :func:`run_case` for one case of ``plan`` (JSON-serializable)."""
    return dict(host=host, encoder=encoder, plan=plan.case_plan(host, encoder), repeats=plan.repeats[host],
                warmup=plan.warmup[host],
                variants=default_variants(host, plan.budgets[host], plan.separate[host], plan.nograd[host],
                                          plan.codefrozen),
                case_warmup=plan.case_warmup, threads=plan.threads, device=plan.device, scene_seed=plan.scene_seed,
                vocab_size=plan.big_vocab if host == "spatiallm1.1" else None)


def run_worker_subprocess(kwargs: Dict[str, Any], malloc_shim: Optional[Path] = None) -> Dict[str, Any]:
    """Run one case in a fresh Python process (thread environment set, the malloc counter preloaded if given)."""
    with tempfile.TemporaryDirectory(prefix="rgbb_overhead_") as tmp:
        out = Path(tmp) / "case.json"
        env = {**os.environ, "OMP_NUM_THREADS": str(kwargs["threads"]), "MKL_NUM_THREADS": str(kwargs["threads"]),
               "TOKENIZERS_PARALLELISM": "false"}
        if malloc_shim is not None:
            env["LD_PRELOAD"] = " ".join([str(malloc_shim), *([env["LD_PRELOAD"]] if env.get("LD_PRELOAD") else [])])
            env[MALLOC_SHIM_ENV] = str(malloc_shim)
        cmd = [sys.executable, str(SCRIPT), "--worker", json.dumps(kwargs), "--worker-out", str(out)]
        proc = subprocess.run(cmd, env=env)
        if proc.returncode != 0 or not out.is_file():
            raise RuntimeError(f"benchmark worker for {kwargs['host']}/{kwargs['encoder']} failed (exit {proc.returncode})")
        return json.loads(out.read_text())


def run_plan(plan: Plan, in_process: bool = False, log: Callable[[str], None] = print,
             malloc_shim: bool = True) -> Dict[str, Any]:
    """Run every case of ``plan`` with a non-empty plan; returns the report dict (``command``/``note`` unset).

    ``malloc_shim``: on CPU, compile and preload the malloc counter into the workers (peak live bytes); without it
    (or in-process) peak memory falls back to the resident set.
    """
    t0 = time.perf_counter()
    machine = machine_info(plan.threads, plan.device)
    shim = build_malloc_shim() if malloc_shim and not in_process and plan.device == "cpu" else None
    machine["malloc_shim"] = str(shim) if shim else None
    if malloc_shim and shim is None and plan.device == "cpu" and not in_process:
        log("malloc counter unavailable (needs Linux, glibc and a C compiler): peak memory from the resident set")
    results = []
    for host, encoder in plan.cases:
        kwargs = case_kwargs(plan, host, encoder)
        if not kwargs["plan"]:
            log(f"[{host}/{encoder}] skipped (empty plan)")
            continue
        results.append(run_case(**kwargs, log=log) if in_process else run_worker_subprocess(kwargs, shim))
    machine["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return {
        "schema": SCHEMA,
        "machine": machine,
        "settings": {**asdict(plan), "in_process": bool(in_process)},
        "results": results,
        "targets": {"cpu": evaluate_targets(results, "cpu"), "wall": evaluate_targets(results, "wall")},
        "elapsed_s": time.perf_counter() - t0,
    }


def main(argv: Optional[Sequence[str]] = None) -> int:
    args, plan = parse_args(argv)
    if args.worker:
        kwargs = json.loads(args.worker)
        result = run_case(**kwargs, log=lambda m: print(m, flush=True))
        Path(args.worker_out).write_text(json.dumps(result))
        return 0
    if args.replot:
        src = Path(args.replot)
        report = json.loads(src.read_text())
        report["targets"] = {"cpu": evaluate_targets(report["results"], "cpu"),
                             "wall": evaluate_targets(report["results"], "wall")}
        src.write_text(json.dumps(report, indent=1))
        plot(report["results"], src.with_suffix(".png"))
        lines = summary_lines(report)
        src.with_suffix(".txt").write_text("\n".join([report.get("command", ""), report.get("note", ""), *lines]) + "\n")
        print("\n".join(lines))
        return 0
    report = run_plan(plan, in_process=args.in_process, log=lambda m: print(m, flush=True),
                      malloc_shim=not args.no_malloc_shim)
    report["command"] = " ".join(["python", "benchmarks/overhead.py", *(sys.argv[1:] if argv is None else list(argv))])
    report["note"] = args.note
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    png = Path(args.png) if args.png else out.with_suffix(".png")
    plot(report["results"], png)
    lines = summary_lines(report)
    out.with_suffix(".txt").write_text("\n".join([report["command"], report["note"], *lines]) + "\n")
    print("\n".join(lines))
    print(f"\nwrote {out}, {png} and {out.with_suffix('.txt')} in {report['elapsed_s'] / 60:.1f} min")
    return 0
