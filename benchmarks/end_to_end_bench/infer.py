"""Per-scene inference end to end: prefill + greedy decode of a forced answer length, wrapped against unwrapped.

One ``generate`` call per (variant, repeat) decodes ``max(tokens)`` new tokens greedily with EOS suppressed
(``min_new_tokens = max_new_tokens``), so the wrapped and the unwrapped model decode the same count. A logits
processor marks the clock at every decode step; the time to the t-th new token is read off the same call for every
t in ``tokens`` (greedy decoding of the first t tokens does not depend on how many come after), so a 1500-token
run also gives the 600-token figure. The encoder's outermost call (input hook, encoder, class-filtered passes,
shift) is timed by :class:`~.clock.EncoderClock`; ``e`` = encoder time / total time of the *unwrapped* run of the
same repeat at the same t, and the floor is ``1 + f * e`` (K+1 = 4 encoder passes over the foreground fraction f).
"""

from __future__ import annotations

import gc
from typing import Any, Callable, Dict, List, Optional, Sequence

import torch
from transformers import LogitsProcessor, LogitsProcessorList

from overhead_bench import PeakMemory, spread, state_bytes
from overhead_bench.variants import VariantSwitcher

from .clock import Clock, EncoderClock


class StepMarks(LogitsProcessor):
    """Marks the clock each time ``generate`` scores a new token (call i follows forward i; call 0 the prefill)."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.marks: List[Any] = []

    def __call__(self, input_ids, scores):
        self.marks.append(self.clock.mark())
        return scores


def generate_run(model, inp, variant: str, tokens: Sequence[int], clock: Clock, enc: EncoderClock,
                 memory: PeakMemory, device: torch.device, dtype: Optional[torch.dtype] = None,
                 pad_token_id: Optional[int] = None) -> Dict[str, Any]:
    """One timed ``generate`` of ``max(tokens)`` new tokens; times at each t of ``tokens``, encoder time, peak."""
    cols = 9 if variant == "unwrapped" else 12
    clouds = inp.rows[None, :, :cols].to(device)
    ids = inp.prompt_ids[None].to(device)
    t_max = int(max(tokens))
    marks = StepMarks(clock)
    gc.collect()
    enc.reset()
    clock.sync()
    memory.start()
    start = clock.mark()
    with torch.no_grad():
        out = model.generate(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=clouds,
                             max_new_tokens=t_max, min_new_tokens=t_max, do_sample=False, num_beams=1, use_cache=True,
                             logits_processor=LogitsProcessorList([marks]), pad_token_id=pad_token_id)
    end = clock.mark()
    clock.sync()
    peaks = memory.stop()
    new = int(out.shape[1] - ids.shape[1])
    if new != t_max or len(marks.marks) != t_max:
        raise RuntimeError(f"generate decoded {new} tokens ({len(marks.marks)} steps), expected {t_max}")
    e = enc.summary()
    sb = state_bytes(model)
    by_t = {}
    for t in tokens:
        s = clock.seconds(start, marks.marks[int(t) - 1])
        by_t[str(int(t))] = {"time_s": s["time"], "wall_s": s["wall"], "cpu_s": s["cpu"]}
    pre = clock.seconds(start, marks.marks[0])
    total = clock.seconds(start, end)
    return {
        "tokens": by_t,
        "prefill_s": pre["time"],
        "generate_s": total["time"], "generate_wall_s": total["wall"],
        "encoder_s": e["encoder_forward_s"], "encoder_calls": e["encoder_calls"],
        "new_tokens": new,
        "peak_delta_bytes": peaks["delta"], "rss_peak_delta_bytes": peaks["rss_delta"],
        "state_bytes": sb, "peak_bytes": None if peaks["delta"] is None else sb + peaks["delta"],
    }


def _ratios(repeats: List[Dict[str, Dict[str, Any]]], get: Callable[[Dict[str, Any]], Optional[float]]) -> List[float]:
    out = []
    for r in repeats:
        a, b = get(r["auto"]), get(r["unwrapped"])
        if a is not None and b:
            out.append(a / b)
    return out


def summarize_infer(repeats: List[Dict[str, Dict[str, Any]]], tokens: Sequence[int], f: float) -> Dict[str, Any]:
    """Per t: paired ratio (time basis and wall), e and the floor 1 + f * e per repeat, unwrapped seconds; peak."""
    out: Dict[str, Any] = {}
    for t in tokens:
        k = str(int(t))
        ratio = spread(_ratios(repeats, lambda s: s["tokens"][k]["time_s"]))
        wall = spread(_ratios(repeats, lambda s: s["tokens"][k]["wall_s"]))
        shares = [r["unwrapped"]["encoder_s"] / r["unwrapped"]["tokens"][k]["time_s"] for r in repeats]
        e = spread(shares)
        floor = spread([1.0 + f * s for s in shares])
        out[k] = {
            "ratio": ratio["median"], "iqr": [ratio["q1"], ratio["q3"]], "range": [ratio["min"], ratio["max"]],
            "n": ratio["n"],
            "floor": floor["median"], "encoder_share": e["median"],
            "ratio_to_floor": None if ratio["median"] is None else ratio["median"] / floor["median"],
            "wall_ratio": wall["median"], "wall_iqr": [wall["q1"], wall["q3"]],
            "wall_s": spread([r["unwrapped"]["tokens"][k]["wall_s"] for r in repeats])["median"],
            "wrapped_wall_s": spread([r["auto"]["tokens"][k]["wall_s"] for r in repeats])["median"],
            "time_s": spread([r["unwrapped"]["tokens"][k]["time_s"] for r in repeats])["median"],
            "wrapped_time_s": spread([r["auto"]["tokens"][k]["time_s"] for r in repeats])["median"],
        }
    peak = spread(_ratios(repeats, lambda s: s["peak_bytes"]))
    rss = spread(_ratios(repeats, lambda s: None if s["rss_peak_delta_bytes"] is None else
                         s["state_bytes"] + s["rss_peak_delta_bytes"]))
    prefill = spread(_ratios(repeats, lambda s: s["prefill_s"]))
    return {"tokens": out, "peak_ratio": peak["median"], "peak_iqr": [peak["q1"], peak["q3"]],
            "rss_peak_ratio": rss["median"], "prefill_ratio": prefill["median"],
            "unwrapped_peak_bytes": spread([r["unwrapped"]["peak_bytes"] for r in repeats])["median"],
            "encoder_calls_wrapped": [r["auto"]["encoder_calls"] for r in repeats],
            "encoder_calls_unwrapped": [r["unwrapped"]["encoder_calls"] for r in repeats]}


def run_infer(model, tokenizer, inp, tokens: Sequence[int], repeats: int, clock: Clock, memory: PeakMemory,
              device: torch.device, log: Callable[[str], None] = print, warmup: int = 0,
              label: str = "", on_repeat=None) -> Dict[str, Any]:
    """Interleaved (ABBA) repeats of unwrapped / wrapped (defaults) generate; the summary and the raw repeats."""
    enc = EncoderClock(model.point_backbone, clock)
    switcher = VariantSwitcher(model)
    kept: List[Dict[str, Dict[str, Any]]] = []
    variants = ["unwrapped", "auto"]
    try:
        for r in range(warmup + repeats):
            order = variants if r % 2 == 0 else variants[::-1]
            rep = {}
            for v in order:
                switcher.set(v)
                rep[v] = generate_run(model, inp, v, tokens, clock, enc, memory, device,
                                      pad_token_id=tokenizer.pad_token_id)
                log(f"{label} repeat {r}{' (warm-up)' if r < warmup else ''} {v}: "
                    + ", ".join(f"{t} tok {rep[v]['tokens'][str(int(t))]['time_s']:.1f} s" for t in tokens)
                    + f" (prefill {rep[v]['prefill_s']:.1f} s, encoder {rep[v]['encoder_s']:.1f} s)")
            switcher.set("unwrapped")
            if r >= warmup:
                kept.append(rep)
                if on_repeat is not None:
                    on_repeat(_result(kept, tokens, inp.foreground_fraction))
    finally:
        enc.remove()
        if switcher.current != "unwrapped":
            switcher.set("unwrapped")
    return _result(kept, tokens, inp.foreground_fraction)


def _result(kept, tokens, f) -> Dict[str, Any]:
    return {"summary": {**summarize_infer(kept, tokens, f), "n_repeats": len(kept)}, "repeats": list(kept)}
