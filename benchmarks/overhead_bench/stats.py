"""Statistics of repeated runs: spreads, paired (per-repeat) ratios, prototype agreement."""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch


def spread(values: Sequence[float]) -> Dict[str, Any]:
    """Median, quartiles (linear interpolation), min, max and count of ``values`` (NaN-free)."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"median": None, "q1": None, "q3": None, "min": None, "max": None, "n": 0}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "min": float(v.min()), "max": float(v.max()),
            "n": int(v.size)}


RATIO_FIELDS = ("wall_s", "cpu_s", "encoder_wall_s", "encoder_cpu_s", "peak_bytes", "peak_delta_bytes",
                "rss_peak_delta_bytes")


def paired_ratios(repeats: Sequence[Dict[str, Dict[str, Any]]], variant: str, key: str) -> List[Optional[float]]:
    """Per repeat i: ``repeats[i][variant][key] / repeats[i]["unwrapped"][key]`` (None where undefined)."""
    out = []
    for r in repeats:
        a, b = r[variant].get(key), r["unwrapped"].get(key)
        out.append(None if a is None or not b else float(a) / float(b))
    return out


def summarize_ratios(repeats: Sequence[Dict[str, Dict[str, Any]]], variants: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """For each wrapped variant and field of :data:`RATIO_FIELDS`: :func:`spread` of the paired ratios."""
    return {v: {k: spread(paired_ratios(repeats, v, k)) for k in RATIO_FIELDS} for v in variants if v != "unwrapped"}


def prototype_agreement(exact: Sequence[Tuple[torch.Tensor, torch.Tensor]],
                        other: Sequence[Tuple[torch.Tensor, torch.Tensor]]) -> Dict[str, Any]:
    """Cosine similarity and max |difference| of prototypes of the same scenes (present groups only)."""
    cos, dev = [], 0.0
    for (pe, present), (po, _) in zip(exact, other):
        for k in torch.nonzero(present).flatten().tolist():
            cos.append(float(torch.nn.functional.cosine_similarity(pe[k], po[k], dim=0)))
            dev = max(dev, float((pe[k] - po[k]).abs().max()))
    return {"cosine_min": min(cos) if cos else None, "cosine_per_group": cos, "max_abs_diff": dev}


def cross_group_cosine(exact: Sequence[Tuple[torch.Tensor, torch.Tensor]]) -> Optional[float]:
    """Largest cosine between the exact prototypes of two *different* groups of one scene.

    The scale against which a prototype cosine means something: with random encoder weights all tokens share a
    large common direction, so even different groups' prototypes can be close.
    """
    best = None
    for pe, present in exact:
        idx = torch.nonzero(present).flatten().tolist()
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                c = float(torch.nn.functional.cosine_similarity(pe[idx[a]], pe[idx[b]], dim=0))
                best = c if best is None else max(best, c)
    return best


def format_spread(s: Optional[Dict[str, Any]]) -> str:
    if not s or s.get("median") is None:
        return "n/a"
    return f"{s['median']:.3f} [{s['q1']:.3f}-{s['q3']:.3f}]"
