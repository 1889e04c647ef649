"""The reading gate: before any variant comparison, the raw-input host must provably read its points.

On the test split, the pretrained raw Sonata-like host (the host every variant starts from) must show

* ``wall_gap`` >= ``cfg.gate_wall_gap``: held-out loss of the wall lines with another scene's points minus with the
  scene's own (nats / token);
* ``extent_corr`` >= ``cfg.gate_extent_corr``: Pearson correlation of the decoded room extent (x and y of the
  walls' bounding box) with the truth;
* ``wall_f1_corrected`` > ``constant_wall_f1_corrected``: corrected wall F1@0.25 of its greedy answers above the
  constant-answer floor (:mod:`.floors`).

A host that fails answers from the language prior, and no input variant can then make a difference: the driver
skips the LLM ablation when ``cfg.require_gate`` is set (the probe still runs; it needs no LLM).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence

import torch

from .config import BenchConfig
from .decode import default_max_new_tokens, generate_layouts
from .evaluate import evaluate_predictions, extent_correlation, room_extent
from .hosts import build_host, load_pretrained
from .io import write_json
from .prepare import load_task_data
from .variants import get_variants
from ..layout import Layout


def gate_verdict(wall_gap: Optional[float], extent_corr: Optional[float], wall_f1_corrected: Optional[float],
                 constant_wall_f1_corrected: Optional[float], cfg: BenchConfig) -> Dict[str, Any]:
    """The gate's entry of ``results.json`` (module docstring); a missing number fails its check."""
    checks = {
        "wall_gap": wall_gap is not None and wall_gap >= cfg.gate_wall_gap,
        "extent_corr": extent_corr is not None and extent_corr >= cfg.gate_extent_corr,
        "wall_f1_corrected": (wall_f1_corrected is not None and constant_wall_f1_corrected is not None
                              and wall_f1_corrected > constant_wall_f1_corrected),
    }
    return {"wall_gap": wall_gap, "extent_corr": extent_corr, "wall_f1_corrected": wall_f1_corrected,
            "constant_wall_f1_corrected": constant_wall_f1_corrected, "checks": checks, "passed": all(checks.values()),
            "thresholds": {"wall_gap": cfg.gate_wall_gap, "extent_corr": cfg.gate_extent_corr}}


def decoded_extents(pred_dir: Path, records: Sequence) -> list:
    """(decoded extent, true extent) per test scene (see :func:`~.evaluate.room_extent`)."""
    pairs = []
    for rec in records:
        path = Path(pred_dir) / f"{rec.scene_id}.txt"
        pred = Layout.from_file(str(path), warn=False) if path.is_file() else Layout()
        pairs.append((room_extent(pred), room_extent(rec.load().layout)))
    return pairs


def run_gate(cfg: BenchConfig, pretrained: Mapping[str, Any], floors: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """Decode the test split with the pretrained raw Sonata-like host and apply the gate (module docstring);
    writes ``reference/gate/`` (pred, raw, eval.json) and ``reference/gate.json`` (reused while the config's
    ``reference_fingerprint`` matches)."""
    done = load_gate(cfg)
    if done is not None:
        return done
    torch.set_num_threads(int(cfg.threads))
    data = load_task_data(cfg, get_variants(["raw"])[0], preload=False)
    tokenizer, test_recs, test_ds = data.tokenizer, data.test_recs, data.test_ds
    model = build_host("sonata", tokenizer, cfg, cfg.pretrain_seed)
    if cfg.pretrain_steps > 0:
        load_pretrained(model, cfg, "sonata")
    out = Path(cfg.out_dir) / "reference" / "gate"
    max_new = default_max_new_tokens([data.train_ds, test_ds], cfg)
    gen = generate_layouts(model, test_ds, test_recs, tokenizer, cfg, out, False, max_new)
    summary, full = evaluate_predictions(data.meta_csv, data.gt_dir, out / "pred")
    write_json(out / "eval.json", full)
    ext = extent_correlation(decoded_extents(out / "pred", test_recs))
    res = pretrained.get("sonata") or {}
    own, other = (res.get("held_out") or {}).get("nll_wall"), (res.get("held_out_other_scene_points") or {}).get("nll_wall")
    gap = None if own is None or other is None else other - own
    const = next((f for f in floors if f["variant"] == "floor_constant"), None)
    const_f1 = None if const is None else const["conditions"]["base"]["metrics"].get("corr_wall_f1@0.25")
    gate = gate_verdict(gap, ext["extent_corr"], summary.get("corr_wall_f1@0.25"), const_f1, cfg)
    gate.update({"extent_mae_m": ext["extent_mae_m"], "wall_f1": summary.get("wall_f1@0.25"),
                 "constant_wall_f1": None if const is None else const["conditions"]["base"]["metrics"].get("wall_f1@0.25"),
                 "summary": summary, "generation": gen, "pretrain_steps": cfg.pretrain_steps,
                 "fingerprint": cfg.reference_fingerprint()})
    write_json(Path(cfg.out_dir) / "reference" / "gate.json", gate)
    return gate


def load_gate(cfg: BenchConfig) -> Optional[Dict[str, Any]]:
    """The finished gate of this config (``reference/gate.json`` with a matching reference fingerprint), or None."""
    path = Path(cfg.out_dir) / "reference" / "gate.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return data if data.get("fingerprint") == cfg.reference_fingerprint() else None
