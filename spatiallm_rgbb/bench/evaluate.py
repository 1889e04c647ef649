"""Step 5 of the benchmark's data flow: scoring. SpatialLM-protocol F1 of decoded layouts (official and
corrected), the teacher-forced held-out loss per kind of layout line, and the same loss with another scene's
points (how much a model reads its point tokens at all).

Every evaluation runs twice through :func:`spatiallm_rgbb.eval.evaluate`: as the official script does (signed
plane distance, shifted box z) and corrected (``corrected_distance`` and ``corrected_box_z``); the corrected
columns carry the prefix ``corr_`` (see :mod:`.metrics`). The official plane test is signed, so a wall parallel to
the truth on one side matches at any distance: a constant answer scores high there and much lower corrected.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from ..data.dataset import training_layout_text
from ..eval import evaluate
from .config import BenchConfig
from .metrics import CORRECTED_PREFIX, summary_metrics
from .prepare import HOST_COLUMNS, scene_offset

LINE_KINDS = (("wall", "wall_"), ("door", "door_"), ("window", "window_"), ("box", "bbox_"))
# which held-out loss a token of each line kind counts towards (besides "all")
_NLL_GROUPS = {"wall": ("wall",), "door": ("opening", "door"), "window": ("opening",), "box": ("box",)}
NLL_KEYS = ("wall", "opening", "door", "box", "all")


def evaluate_predictions(meta_csv: Path, gt_dir: Path, pred_dir: Path) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """(flat summary with official and ``corr_`` columns, ``{"official": result, "corrected": result}``)."""
    official = evaluate(str(meta_csv), str(gt_dir), str(pred_dir), verbose=False)
    corrected = evaluate(str(meta_csv), str(gt_dir), str(pred_dir), verbose=False, corrected_distance=True,
                         corrected_box_z=True, slices=False)
    summary = summary_metrics(official)
    summary.update({CORRECTED_PREFIX + k: v for k, v in summary_metrics(corrected).items()})
    return summary, {"official": official, "corrected": corrected}


def token_line_kinds(tokenizer, answer: str) -> Tuple[List[int], List[str]]:
    """Token ids of ``answer`` and, per token, the kind of layout line it belongs to (``wall``, ``door``,
    ``window``, ``box`` or ``other``); a line's newline belongs to that line."""
    enc = tokenizer(answer, add_special_tokens=False, return_offsets_mapping=True)
    line_kind = []
    for line in answer.split("\n"):
        kind = next((k for k, prefix in LINE_KINDS if line.startswith(prefix)), "other")
        line_kind += [kind] * (len(line) + 1)
    kinds = [line_kind[start] if start < len(line_kind) else "other" for start, _ in enc["offset_mapping"]]
    return list(enc["input_ids"]), kinds


def teacher_forced_nll(model, dataset, records: list, tokenizer, cfg: BenchConfig, keep_code: bool) -> Dict[str, Any]:
    """Held-out next-token loss (nats / token) of the ground-truth answers, split by the kind of layout line:
    ``nll_wall``, ``nll_opening`` (doors and windows), ``nll_door``, ``nll_box``, ``nll_all`` (every answer token,
    end included); None where the answers hold no such line.

    A low-variance diagnostic beside the F1 of free decoding: it shows whether a variant's input makes the right
    answer more likely even where greedy decoding does not yet get the geometry within the IoU thresholds.
    """
    sums: Dict[str, float] = {}
    counts: Dict[str, int] = {}
    model.eval()
    for i, rec in enumerate(records):
        sample = dataset[i]
        labels = sample["labels"]
        target = labels[labels != -100]
        loaded = rec.load()
        ids, kinds = token_line_kinds(tokenizer, training_layout_text(loaded.layout, scene_offset(loaded), cfg.num_bins))
        n_end = len(target) - len(ids)
        if n_end < 0 or target[: len(ids)].tolist() != ids:
            raise RuntimeError(f"scene {rec.scene_id}: re-tokenized answer does not match the dataset's labels")
        kinds = kinds + ["end"] * n_end
        clouds = sample["point_clouds"][None]
        if not keep_code:
            clouds = clouds[..., :HOST_COLUMNS]
        with torch.no_grad():
            logits = model(input_ids=sample["input_ids"][None], attention_mask=sample["attention_mask"][None],
                           point_clouds=clouds).logits[0]
        a = len(target)
        nll = F.cross_entropy(logits[-a - 1:-1].float(), target, reduction="none").tolist()
        for kind, value in zip(kinds, nll):
            for key in _NLL_GROUPS.get(kind, ()) + ("all",):
                sums[key] = sums.get(key, 0.0) + value
                counts[key] = counts.get(key, 0) + 1
    return {f"nll_{k}": sums[k] / counts[k] if counts.get(k) else None for k in NLL_KEYS}


class OtherScenePoints:
    """A dataset view that pairs scene i's prompt and answer with scene i+1's point cloud: the held-out loss on
    it, against the real pairing, shows how much a model reads its point tokens (equal: not at all)."""

    def __init__(self, dataset) -> None:
        if len(dataset) < 2:
            raise ValueError(f"OtherScenePoints needs at least 2 scenes, got {len(dataset)}")
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        sample = dict(self.dataset[index])
        sample["point_clouds"] = self.dataset[(index + 1) % len(self.dataset)]["point_clouds"]
        return sample


def other_scene_nll(model, dataset, records: list, tokenizer, cfg: BenchConfig, keep_code: bool) -> Dict[str, Any]:
    """:func:`teacher_forced_nll` on :class:`OtherScenePoints` (every value None with fewer than 2 scenes)."""
    if len(dataset) < 2:
        return {f"nll_{k}": None for k in NLL_KEYS}
    return teacher_forced_nll(model, OtherScenePoints(dataset), records, tokenizer, cfg, keep_code)


def room_extent(layout) -> Optional[np.ndarray]:
    """(x extent, y extent) in metres of a layout's walls (their end points' bounding box), None without walls."""
    if not layout.walls:
        return None
    xy = np.array([[w.ax, w.ay] for w in layout.walls] + [[w.bx, w.by] for w in layout.walls], dtype=float)
    return xy.max(axis=0) - xy.min(axis=0)


def extent_correlation(pairs: Sequence[Tuple[Optional[np.ndarray], Optional[np.ndarray]]]) -> Dict[str, Any]:
    """Pearson correlation of decoded vs true room extents over scenes and both axes (a scene whose decoded
    layout has no wall counts as extent 0). ``{"extent_corr", "extent_mae_m", "n"}``; corr None below 3 pairs or
    without variance."""
    pred, true = [], []
    for p, t in pairs:
        if t is None:
            continue
        pred += list(np.zeros(2) if p is None else p)
        true += list(t)
    if len(true) < 3 or np.std(pred) == 0 or np.std(true) == 0:
        corr = None
    else:
        corr = float(np.corrcoef(pred, true)[0, 1])
    mae = float(np.mean(np.abs(np.subtract(pred, true)))) if true else None
    return {"extent_corr": corr, "extent_mae_m": mae, "n": len(true) // 2}
