"""Measurement units (one inference token count, one recipe, one CLI run) and the worker that runs them.

A worker process builds the host once per encoder and runs its units in order; after every repeat it rewrites the
unit's progress line, after every unit it appends the unit's result to the run's partial JSONL file, so a stopped
run keeps what it measured (and ``--resume`` skips finished units). ``deadline`` (epoch seconds): no new repeat
starts after it.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import torch

from overhead_bench import PeakMemory, build_host, make_input
from overhead_bench.constants import DEFAULT_SCENE_SEED

from .cli import run_cli
from .clock import Clock
from .infer import run_infer
from .train import run_train


def unit_id(u: Dict[str, Any]) -> str:
    if u["kind"] == "infer":
        return f"infer/{u['encoder']}/{u['tokens']}"
    if u["kind"] == "cli":
        return f"cli/{u['encoder']}/{u['tokens']}"
    return f"train/{u['encoder']}/{u['recipe']}/{u['points']}"  # one recipe may be measured at several sizes


class _Deadline(Exception):
    pass


def mem_available_bytes() -> Optional[int]:
    """``MemAvailable`` of /proc/meminfo (None where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def start_memory_guard(min_available: float, partial: Path, what: Callable[[], str], interval: float = 0.5) -> None:
    """On a shared machine: end this worker (exit 3, a line in the partial file) when the machine's available
    memory falls below ``min_available`` bytes, before the kernel's OOM killer picks someone's process."""
    import threading

    if not min_available or mem_available_bytes() is None:
        return

    def watch():
        while True:
            avail = mem_available_bytes()
            if avail is not None and avail < min_available:
                msg = (f"memory guard: {avail / 2**30:.1f} GiB available < {min_available / 2**30:.1f} GiB during "
                       f"{what()}: worker stopped")
                print(msg, flush=True)
                append_line(partial, {"id": what(), "skipped": "memory_guard", "message": msg})
                os._exit(3)
            time.sleep(interval)

    threading.Thread(target=watch, daemon=True).start()


def append_line(path: Path, record: Dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_lines(path: Path) -> List[Dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut by a kill: ignored, the unit runs again
                continue
    return out


def set_dtype(model, dtype: str) -> None:
    """Inference: the LLM in ``dtype`` and the point encoder in float32 (as SpatialLM and ``infer
    --inference_dtype`` do); training: float32 weights (``--device cuda`` trains under bf16 autocast)."""
    model.to(getattr(torch, dtype))
    model.point_backbone.to(torch.float32)


def run_units(size: str, encoder: str, units: List[Dict[str, Any]], partial: str, device: str = "cpu",
              threads: int = 1, vocab_size: Optional[int] = None, dtype: str = "float32",
              deadline: Optional[float] = None, scene_seed: int = DEFAULT_SCENE_SEED, learning_rate: float = 5e-5,
              min_available_gib: float = 0.0, log: Callable[[str], None] = print) -> None:
    """Run ``units`` (all of one encoder) on one host; results appended to ``partial`` (JSONL)."""
    torch.set_num_threads(int(threads))
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: CUDA is not available on this machine")
    partial_path = Path(partial)
    current = {"unit": "host build"}
    start_memory_guard(min_available_gib * 2**30, partial_path, lambda: current["unit"])
    t0 = time.perf_counter()
    model, tokenizer = build_host(size, encoder, vocab_size=vocab_size)
    model.to(dev)
    n_params = sum(p.numel() for p in model.parameters())
    log(f"[{size}/{encoder}] host built in {time.perf_counter() - t0:.0f} s ({n_params / 1e6:.1f} M parameters, "
        f"vocab {model.config.vocab_size}, {dtype})")
    clock = Clock(dev)
    memory = PeakMemory(dev)
    inputs: Dict[int, Any] = {}

    def get_input(n: int):
        if n not in inputs:
            inputs[n] = make_input(n, tokenizer, scene_seed=scene_seed)
        return inputs[n]

    for u in units:
        uid = unit_id(u)
        current["unit"] = uid
        if deadline is not None and time.time() > deadline:
            log(f"[{uid}] not started: past the deadline")
            append_line(partial_path, {"id": uid, "unit": u, "skipped": "deadline"})
            continue
        t1 = time.perf_counter()
        label = f"[{uid}]"
        progress: Dict[str, Any] = {}

        def on_repeat(result: Dict[str, Any]) -> None:
            progress["last"] = result
            append_line(partial_path, {"id": uid, "unit": u, "progress": True, "result": result})
            if deadline is not None and time.time() > deadline:
                raise _Deadline()

        set_dtype(model, dtype if u["kind"] == "infer" else "float32")
        try:
            if u["kind"] == "infer":
                inp = get_input(u["points"])
                tokens = sorted({int(t) for t in u.get("checkpoints", []) if int(t) <= u["tokens"]} | {u["tokens"]})
                result = run_infer(model, tokenizer, inp, tokens, u["repeats"], clock, memory, dev, log=log,
                                   label=label, on_repeat=on_repeat)
            elif u["kind"] == "cli":
                result = run_cli(model, tokenizer, u["points"], u["seeds"], u["tokens"], u["repeats"], clock, dev,
                                 log=log, label=label, on_repeat=on_repeat)
            else:
                inp = get_input(u["points"])
                result = run_train(model, tokenizer, inp, u["recipe"], u["variants"], u["repeats"], clock, memory,
                                   dev, learning_rate=learning_rate, log=log, label=label, on_repeat=on_repeat)
        except _Deadline:
            log(f"{label} stopped after {progress['last']['summary'].get('n_repeats')} repeat(s): past the deadline")
            result = {**progress["last"], "stopped": "deadline"}
        if u["kind"] in ("infer", "train"):
            result["input"] = get_input(u["points"]).describe()
        result["seconds"] = time.perf_counter() - t1
        result["load_average_at_end"] = list(os.getloadavg())  # the machine is shared: how loaded it was
        result["memory_method"] = memory.method
        append_line(partial_path, {"id": uid, "unit": u, "result": result})
        log(f"{label} done in {result['seconds'] / 60:.1f} min")
