"""Step 4 of the benchmark's data flow: greedy decoding of every test scene and the decoded text back to a
metric layout in the input frame."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Dict, Sequence

import numpy as np
import torch

from ..layout.decode import decode_layout
from .config import BenchConfig
from .io import write_text
from .prepare import HOST_COLUMNS, scene_offset


def answer_token_count(dataset, index: int) -> int:
    sample = dataset[index]
    return int((sample["labels"] != -100).sum())


def default_max_new_tokens(datasets: Sequence, cfg: BenchConfig) -> int:
    """Longest target answer (tokens, end token included) over the datasets, + 25 % + 16."""
    if cfg.max_new_tokens is not None:
        return int(cfg.max_new_tokens)
    longest = max(answer_token_count(ds, i) for ds in datasets for i in range(len(ds)))
    return int(math.ceil(longest * 1.25)) + 16


def decode_to_layout(text: str, offset: np.ndarray, num_bins: int, source: str):
    """Generated text (bins, shifted frame) -> metric layout in the input frame, and (parsed, total) line counts
    (the decoding :mod:`spatiallm_rgbb.layout.decode` shares with ``infer``)."""
    decoded = decode_layout(text, num_bins, np.asarray(offset, dtype=float), source=source)
    return decoded.layout, decoded.parsed_lines, decoded.total_lines


def _generate_one(model, ids, clouds, tokenizer, max_new_tokens: int):
    mask = torch.ones_like(ids)
    with torch.no_grad():
        return model.generate(input_ids=ids, attention_mask=mask, point_clouds=clouds, max_new_tokens=max_new_tokens,
                              do_sample=False, eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id)


def generate_layouts(model, dataset, records: list, tokenizer, cfg: BenchConfig, out_dir: Path, keep_code: bool,
                     max_new_tokens: int, measure_prefill: bool = False) -> Dict[str, Any]:
    """Decode every scene greedily, one scene per ``generate`` call; write ``pred/<id>.txt`` (metric) and
    ``raw/<id>.txt`` (decoded text). Returns latency and parse statistics."""
    pred_dir, raw_dir = out_dir / "pred", out_dir / "raw"
    pred_dir.mkdir(parents=True, exist_ok=True)
    raw_dir.mkdir(parents=True, exist_ok=True)
    model.eval()
    prompt_len = len(dataset.prompt_ids)
    times, prefill, new_tokens = [], [], []
    c0 = time.process_time()
    parsed_lines = total_lines = truncated = 0
    for i, rec in enumerate(records):
        sample = dataset[i]
        clouds = sample["point_clouds"][None]
        if not keep_code:
            clouds = clouds[..., :HOST_COLUMNS]
        ids = sample["input_ids"][None, :prompt_len]
        if measure_prefill:
            t0 = time.perf_counter()
            with torch.no_grad():
                model(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=clouds)
            prefill.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        out = _generate_one(model, ids, clouds, tokenizer, max_new_tokens)
        times.append(time.perf_counter() - t0)
        gen = out[0, prompt_len:]
        new_tokens.append(int(gen.shape[0]))
        if gen.shape[0] >= max_new_tokens and int(gen[-1]) != tokenizer.eos_token_id:
            truncated += 1
        text = tokenizer.decode(gen, skip_special_tokens=True)
        layout, parsed, total = decode_to_layout(text, scene_offset(rec.load()), cfg.num_bins, source=rec.scene_id)
        parsed_lines += parsed
        total_lines += total
        write_text(raw_dir / f"{rec.scene_id}.txt", text)
        write_text(pred_dir / f"{rec.scene_id}.txt", layout.to_text() + "\n")
    return {
        "latency_s": float(np.mean(times)) if times else None,
        "prefill_s": float(np.mean(prefill)) if prefill else None,
        "new_tokens_mean": float(np.mean(new_tokens)) if new_tokens else None,
        "truncated": int(truncated),
        "cpu_s": time.process_time() - c0,
        "valid_line_rate": parsed_lines / total_lines if total_lines else 0.0,
        "scenes": len(records),
    }
