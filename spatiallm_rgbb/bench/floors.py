"""Prior floors: what an answer that ignores the points scores under the same evaluation.

* ``floor_constant``: one training answer (discretized, shifted frame) given for every test scene: the one that
  scores best on (a sample of) the training split, by the mean of its official and corrected layout F1@0.25
  (chosen on training scenes only; the test split is never looked at).
* ``floor_random``: each test scene gets the answer of a random training scene (seeded; one row per seed).

Both are decoded exactly as a model's text is (bins back to metres, the scene's own positive shift added), so a
model row that does not beat them has learned nothing the prior does not already give. Results have the shape of a
benchmark task result (``variant``, ``seed``, ``conditions.base.metrics``) so they sit in every table.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Dict, List, Sequence

import numpy as np

from ..data.dataset import training_layout_text
from .config import BenchConfig
from .decode import decode_to_layout
from .evaluate import evaluate_predictions
from .io import write_json, write_text
from .prepare import gt_dir_of, scene_offset, write_split_metadata

FLOOR_LABELS = {
    "floor_constant": "Floor: constant answer (best single training layout)",
    "floor_random": "Floor: a random training layout per scene",
}
_RANDOM_FLOOR_TAG = 7_003
Log = Callable[[str], None]


def answers_of(records: Sequence, num_bins: int) -> List[str]:
    """The target texts (bins, shifted frame) of ``records``, in order."""
    out = []
    for rec in records:
        loaded = rec.load()
        out.append(training_layout_text(loaded.layout, scene_offset(loaded), num_bins))
    return out


def write_answers(texts: Sequence[str], records: Sequence, num_bins: int, pred_dir: Path) -> None:
    """``texts[i]`` decoded as scene ``records[i]``'s answer, written as its metric layout under ``pred_dir``."""
    for text, rec in zip(texts, records):
        layout, _, _ = decode_to_layout(text, scene_offset(rec.load()), num_bins, source=rec.scene_id)
        write_text(pred_dir / f"{rec.scene_id}.txt", layout.to_text() + "\n")


def _score(summary: Dict[str, Any]) -> float:
    vals = [summary.get("layout_f1@0.25"), summary.get("corr_layout_f1@0.25")]
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else 0.0


def _floor_result(variant: str, seed: int, summary: Dict[str, Any], extra: Dict[str, Any]) -> Dict[str, Any]:
    gen = {"latency_s": None, "prefill_s": None, "new_tokens_mean": None, "truncated": 0}
    return {"status": "ok", "variant": variant, "seed": seed, "kind": "floor", "parameters": {"trainable": 0, "plugin": 0},
            "train": {"train_time_s": None, "final_loss": None},
            "conditions": {"base": {"metrics": summary, "generation": gen, "control": None}}, **extra}


def constant_floor(cfg: BenchConfig, root: Path, train_recs: list, test_recs: list, meta_csv: Path,
                   max_candidates: int = 24, log: Log = print) -> Dict[str, Any]:
    """The constant-answer floor (module docstring): candidates and selection scenes are the first
    ``max_candidates`` training scenes."""
    out = Path(cfg.out_dir) / "reference"
    sel = train_recs[:max_candidates]
    texts = answers_of(sel, cfg.num_bins)
    sel_meta = write_split_metadata(root, [r.scene_id for r in sel], out / "floor_select" / "metadata.csv")
    scores = []
    for k, text in enumerate(texts):
        pred = out / "floor_select" / f"cand{k}"
        write_answers([text] * len(sel), sel, cfg.num_bins, pred)
        summary, _ = evaluate_predictions(sel_meta, gt_dir_of(cfg), pred)
        scores.append(_score(summary))
    best = int(np.argmax(scores))
    pred = out / "floor_constant" / "pred"
    write_answers([texts[best]] * len(test_recs), test_recs, cfg.num_bins, pred)
    summary, _ = evaluate_predictions(meta_csv, gt_dir_of(cfg), pred)
    log(f"[floor] constant answer: training scene {sel[best].scene_id} (train score {scores[best]:.3f}); test "
        f"wall F1@.25 {summary.get('wall_f1@0.25')} / corrected {summary.get('corr_wall_f1@0.25')}")
    return _floor_result("floor_constant", 0, summary, {"answer_scene": sel[best].scene_id, "answer": texts[best],
                                                          "train_scores": scores})


def random_floor(cfg: BenchConfig, root: Path, train_recs: list, test_recs: list, meta_csv: Path,
                 seed: int) -> Dict[str, Any]:
    """The random-training-layout floor for one seed (module docstring)."""
    rng = np.random.default_rng([_RANDOM_FLOOR_TAG, int(seed)])
    picks = rng.integers(len(train_recs), size=len(test_recs))
    texts = answers_of([train_recs[int(i)] for i in picks], cfg.num_bins)
    pred = Path(cfg.out_dir) / "reference" / f"floor_random_seed{seed}" / "pred"
    write_answers(texts, test_recs, cfg.num_bins, pred)
    summary, _ = evaluate_predictions(meta_csv, gt_dir_of(cfg), pred)
    return _floor_result("floor_random", int(seed), summary, {})


def prior_floors(cfg: BenchConfig, root: Path, train_recs: list, test_recs: list, meta_csv: Path,
                 log: Log = print) -> List[Dict[str, Any]]:
    """Both floors (the random one once per benchmark seed), cached in ``reference/floors.json`` (reused while
    :meth:`~spatiallm_rgbb.bench.config.BenchConfig.reference_fingerprint` matches)."""
    path = Path(cfg.out_dir) / "reference" / "floors.json"
    if path.is_file():
        data = json.loads(path.read_text())
        if data.get("fingerprint") == cfg.reference_fingerprint():
            return data["floors"]
    floors = [constant_floor(cfg, root, train_recs, test_recs, meta_csv, log=log)]
    floors += [random_floor(cfg, root, train_recs, test_recs, meta_csv, s) for s in cfg.seeds]
    write_json(path, {"fingerprint": cfg.reference_fingerprint(), "floors": floors})
    return floors


def quantization_ceiling(cfg: BenchConfig, test_recs: list, meta_csv: Path) -> Dict[str, Any]:
    """Evaluate the ground truth itself after the round trip the models' answers go through (positive shift,
    discretization at ``num_bins``, back): the best score any variant can reach at this ``num_bins``."""
    out = Path(cfg.out_dir) / "reference" / "gt_quantized" / "pred"
    write_answers(answers_of(test_recs, cfg.num_bins), test_recs, cfg.num_bins, out)
    summary, _ = evaluate_predictions(meta_csv, gt_dir_of(cfg), out)
    return summary
