"""The issue's overhead targets, evaluated over the measured rows."""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

import numpy as np

from .constants import APPROX_PREFIX


def evaluate_targets(results: Sequence[Dict[str, Any]], key: str = "cpu") -> List[Dict[str, Any]]:
    """The issue's targets over every measured row; ``key`` "wall" or "cpu" picks the timing basis.

    Encoder side exact: median encoder ratio (auto, prefill) <= 1.10 (1 + f). Approximate: encoder ratio
    (approx@B, prefill) <= 1.25 and prototype cosine >= 0.99. Prefill at SpatialLM1.1 scale, 50k points: <= 1.10.
    Training step, frozen encoder: <= 1.15. Peak memory at SpatialLM1.1 scale (peak_bytes, auto): <= 1.10.
    """
    t_field = "wall_s" if key == "wall" else "cpu_s"
    e_field = "encoder_wall_s" if key == "wall" else "encoder_cpu_s"
    out = []

    def add(name, where, s, limit, met=None, **extra):
        out.append({"target": name, **where, "basis": key, "value": s["median"], "iqr": [s["q1"], s["q3"]],
                    "range": [s["min"], s["max"]], "n": s["n"], "limit": limit,
                    "met": bool(s["median"] <= limit) if met is None else bool(met), **extra})

    for case in results:
        big = case["host"] == "spatiallm1.1"
        for row in case["rows"]:
            where = {"host": case["host"], "encoder": case["encoder"], "n_points": row["n_points"], "op": row["op"]}
            auto = row["ratios"].get("auto", {})
            if row["op"] == "prefill":
                if auto.get(e_field, {}).get("median") is not None:
                    add("encoder_exact_within_10pct_of_floor", where, auto[e_field], 1.10 * row["floor"],
                        floor=row["floor"], ratio_to_floor=auto[e_field]["median"] / row["floor"])
                for v in row["variants"]:
                    s = row["ratios"].get(v, {}).get(e_field, {})
                    if v.startswith(APPROX_PREFIX) and s.get("median") is not None:
                        cos = row["prototypes"].get(v, {}).get("cosine_min")
                        add("approx_encoder_le_1.25_cos_ge_0.99", {**where, "variant": v}, s, 1.25,
                            met=s["median"] <= 1.25 and cos is not None and cos >= 0.99, cosine_min=cos)
                if big and row["n_points"] == 50_000 and auto.get(t_field, {}).get("median") is not None:
                    share = float(np.median([r["unwrapped"][e_field] / r["unwrapped"][t_field] for r in row["repeats"]]))
                    add("prefill_spatiallm11_50k_le_1.10", where, auto[t_field], 1.10, encoder_share=share,
                        floor_from_encoder_share=1.0 + row["foreground_fraction"] * share)
            # the default, and the train_code_stem=False recipe where it was measured (reported as its own line)
            for v in ("auto", "codefrozen"):
                r = row["ratios"].get(v, {})
                vwhere = where if v == "auto" else {**where, "variant": v}
                if row["op"] == "train_frozen" and r.get(t_field, {}).get("median") is not None:
                    add("train_frozen_le_1.15", vwhere, r[t_field], 1.15)
                if big and key == "cpu" and r.get("peak_bytes", {}).get("median") is not None:
                    s = r["peak_bytes"]
                    out.append({"target": "peak_memory_spatiallm11_le_1.10", **vwhere, "basis": "peak_bytes",
                                "value": s["median"], "iqr": [s["q1"], s["q3"]], "range": [s["min"], s["max"]],
                                "n": s["n"], "limit": 1.10, "met": bool(s["median"] <= 1.10)})
    return out
