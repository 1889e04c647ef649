"""One benchmark case (host, encoder): plans, variants per operation, interleaved (ABBA) measured runs."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any, Callable, Dict, List, Optional, Sequence

import torch

from .constants import DEFAULT_SCENE_SEED, OPS
from .inputs import BenchInput, make_input
from .memory import PeakMemory
from .stats import cross_group_cosine, format_spread, prototype_agreement, summarize_ratios
from .timing import EncoderTimer, measure, operation
from .variants import VariantSwitcher, approx_variant, build_host, check_variant


def parse_plan(spec: str) -> Dict[str, List[int]]:
    """``"prefill=10000,50000;train_frozen=50000"`` -> ``{"prefill": [10000, 50000], "train_frozen": [50000]}``.

    An empty spec is an empty plan (the case is skipped). Raises ValueError on unknown ops or point counts < 64.
    """
    plan: Dict[str, List[int]] = {}
    for part in [x.strip() for x in spec.split(";") if x.strip()]:
        op, sep, pts = part.partition("=")
        op = op.strip()
        if not sep or op not in OPS:
            raise ValueError(f"plan entry {part!r}: expected '<op>=<N>,<N>...' with op in {list(OPS)}")
        counts = [int(float(x)) for x in pts.split(",") if x.strip()]
        if not counts or min(counts) < 64:
            raise ValueError(f"plan entry {part!r}: expected point counts >= 64")
        plan[op] = counts
    return plan


def default_variants(host: str, budgets: Sequence[int], separate: bool = True, nograd: bool = True,
                     codefrozen: bool = False) -> Dict[str, List[str]]:
    """Variants per op: prefill unwrapped/auto(/separate)/approx@B; training unwrapped/auto (+nograd when the
    encoder trains, +codefrozen when it is frozen)."""
    prefill = ["unwrapped", "auto"] + (["separate"] if separate else []) + [approx_variant(b) for b in budgets]
    return {"prefill": prefill, "train_frozen": ["unwrapped", "auto"] + (["codefrozen"] if codefrozen else []),
            "train_full": ["unwrapped", "auto"] + (["nograd"] if nograd else [])}


def _run_sequence(model, inp: BenchInput, op: str, variants: Sequence[str], repeats: int, warmup: int,
                  timer: EncoderTimer, memory: PeakMemory, switcher: VariantSwitcher, dev: torch.device):
    """Interleaved runs of ``variants`` (ABBA order over repeats); returns (kept repeats, prototypes per variant)."""
    fns = {v: operation(op, model, inp, v, dev) for v in variants}
    kept: List[Dict[str, Dict[str, Any]]] = []
    protos: Dict[str, List] = {v: [] for v in variants}
    for r in range(warmup + repeats):
        order = list(variants) if r % 2 == 0 else list(variants)[::-1]
        rep = {}
        for v in order:
            switcher.set(v)
            switcher.capture.items = []
            rep[v] = asdict(measure(fns[v], model, timer, memory, switcher))
            if r >= warmup:
                protos[v].extend(switcher.capture.items)
        switcher.set("unwrapped")
        if r >= warmup:
            kept.append(rep)
    return kept, protos


def run_case(host: str, encoder: str, plan: Dict[str, List[int]], repeats: int, warmup: int = 0,
             variants: Optional[Dict[str, List[str]]] = None, budgets: Sequence[int] = (4096,),
             case_warmup: bool = True, threads: int = 1, device: str = "cpu", scene_seed: int = DEFAULT_SCENE_SEED,
             log: Callable[[str], None] = print, seed: int = 0, vocab_size: Optional[int] = None) -> Dict[str, Any]:
    """Benchmark one (host, encoder): build the host once, then every (point count, op) of ``plan``.

    Args:
        plan: op -> point counts (see :func:`parse_plan`).
        repeats: measured repeats per (point count, op); within a repeat every variant runs once, the order
            reversed on odd repeats (ABBA).
        warmup: discarded repeats before the first op of each point count (a new input size touches new memory).
        variants: op -> variant names (default :func:`default_variants` with ``budgets``); "unwrapped" is added.
        case_warmup: first run every prefill variant once on the smallest input (discarded).
        vocab_size: see :func:`build_host` (None: the reference tokenizer's).
    Returns:
        dict with ``host``, ``encoder``, ``threads``, ``memory_method``, ``inputs`` and ``rows``: one per (N, op)
        with the raw ``repeats`` [{variant: Sample dict}], ``ratios`` (paired-ratio summaries per variant and
        field), ``prototypes`` (agreement of each non-default variant with ``auto``), ``floor`` = 1 + f.
    """
    torch.set_num_threads(int(threads))
    dev = torch.device(device)
    variants = {op: list(v) for op, v in (variants or default_variants(host, budgets)).items()}
    for op, names in variants.items():
        for name in names:
            check_variant(name)
        if "unwrapped" not in names:
            names.insert(0, "unwrapped")
    t0 = time.perf_counter()
    model, tokenizer = build_host(host, encoder, seed=seed, vocab_size=vocab_size)
    model.to(dev)
    log(f"[{host}/{encoder}] built in {time.perf_counter() - t0:.1f} s "
        f"({sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters)")
    timer = EncoderTimer(model.point_backbone, dev)
    memory = PeakMemory(dev)
    switcher = VariantSwitcher(model, seed=seed)
    points = sorted({n for op in plan for n in plan[op]})
    inputs = {n: make_input(n, tokenizer, scene_seed=scene_seed) for n in points}
    if case_warmup and points:
        t1 = time.perf_counter()
        _run_sequence(model, inputs[points[0]], "prefill", variants["prefill"], 0, 1, timer, memory, switcher, dev)
        log(f"[{host}/{encoder}] case warm-up (prefill, N={points[0]}, every variant once): "
            f"{time.perf_counter() - t1:.0f} s")
    rows = []
    for n in points:
        inp = inputs[n]
        for i, op in enumerate([o for o in OPS if n in plan.get(o, ())]):
            t1 = time.perf_counter()
            kept, protos = _run_sequence(model, inp, op, variants[op], repeats, warmup if i == 0 else 0, timer, memory,
                                         switcher, dev)
            row = {
                "n_points": n,
                "foreground_fraction": inp.foreground_fraction,
                "floor": 1.0 + inp.foreground_fraction,
                "op": op,
                "variants": variants[op],
                "repeats": kept,
                "ratios": summarize_ratios(kept, variants[op]),
                "prototypes": {},
                "seconds": time.perf_counter() - t1,
            }
            if protos.get("auto"):
                row["exact_cross_group_cosine_max"] = cross_group_cosine(protos["auto"])
                for v in variants[op]:
                    if v not in ("unwrapped", "auto") and protos.get(v):
                        row["prototypes"][v] = prototype_agreement(protos["auto"], protos[v])
            rows.append(row)
            r_auto = row["ratios"].get("auto", {})
            log(f"[{host}/{encoder}] N={n} {op}: {row['seconds']:.0f} s; auto: wall x{format_spread(r_auto.get('wall_s'))} "
                f"cpu x{format_spread(r_auto.get('cpu_s'))} encoder(cpu) x{format_spread(r_auto.get('encoder_cpu_s'))} "
                f"(floor {row['floor']:.3f}) peak x{format_spread(r_auto.get('peak_bytes'))}")
    timer.remove()
    return {"host": host, "encoder": encoder, "threads": int(threads), "memory_method": memory.method,
            "rss_method": memory.rss_method,
            "device": device, "vocab_size": int(model.config.vocab_size), "plan": plan, "variants": variants, "inputs": [inputs[n].describe() for n in points],
            "rows": rows, "seconds": time.perf_counter() - t0}
