"""How well the layout oracle recovers true per-point groups: agreement with ``spatiallm_rgbb.synth`` labels.

Each synthetic scene carries the generator's own per-point groups (the surface each point was sampled
from) and its layout; the oracle sees only the points and the layout. Prints the overall agreement,
the per-group recall (share of each true group's points the oracle gives that group) and the confusion
matrix, for the default oracle settings and a few margins, at the default noise (8 mm) or ``--noise_std``.

    python benchmarks/oracle_agreement.py --scenes 20
    python benchmarks/oracle_agreement.py --scenes 20 --noise_std 0.015 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from typing import Dict, List, Optional, Sequence

import numpy as np

from spatiallm_rgbb.codes import GROUP_NAMES
from spatiallm_rgbb.data.oracle import oracle_labels
from spatiallm_rgbb.synth import SceneConfig, generate_scene

#: (name, oracle keyword arguments): the defaults, then what the oracle did before tolerances / with a margin.
SETTINGS = (
    ("default", {}),
    ("no tolerances (old rules)", {"box_margin": 0.0, "opening_margin": 0.0, "z_margin": 0.0, "floor_band": 0.0}),
    ("box_margin 0.02", {"box_margin": 0.02}),
    ("box_margin 0.05", {"box_margin": 0.05}),
    ("floor_band 0 (no floor rule)", {"floor_band": 0.0}),
)


def confusion(scenes: Sequence, **kwargs) -> np.ndarray:
    """(4, 4) int counts: rows = true group, columns = oracle group, summed over ``scenes``."""
    c = np.zeros((4, 4), dtype=np.int64)
    for sc in scenes:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            g = oracle_labels(sc.points, sc.layout, **kwargs).groups
        np.add.at(c, (sc.groups, g), 1)
    return c


def summarize(c: np.ndarray) -> Dict[str, object]:
    """Overall agreement and per-group recall of a confusion matrix."""
    recall = {GROUP_NAMES[k]: float(c[k, k] / max(c[k].sum(), 1)) for k in range(4)}
    return {"agreement": float(np.trace(c) / max(c.sum(), 1)), "recall": recall, "confusion": c.tolist()}


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=20, help="number of default synthetic scenes (seeds 0..N-1)")
    p.add_argument("--noise_std", type=float, default=None, help="xyz noise std in metres (default: the synth's, 0.008)")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    a = p.parse_args(argv)
    cfg = SceneConfig.default() if a.noise_std is None else SceneConfig.default().replace(noise_std=a.noise_std)
    t0 = time.perf_counter()
    scenes = [generate_scene(s, cfg) for s in range(a.scenes)]
    n = sum(sc.num_points for sc in scenes)
    print(f"{a.scenes} scenes, {n} points, noise_std {cfg.noise_std} m")
    out = {"scenes": a.scenes, "points": n, "noise_std": cfg.noise_std, "settings": {}}
    names = [GROUP_NAMES[k] for k in (1, 2, 3, 0)]
    print(f"{'setting':32s} {'overall':>8s} " + " ".join(f"{x:>9s}" for x in names))
    for name, kw in SETTINGS:
        s = summarize(confusion(scenes, **kw))
        out["settings"][name] = dict(s, kwargs=kw)
        print(f"{name:32s} {s['agreement']:8.4f} " + " ".join(f"{s['recall'][x]:9.4f}" for x in names))
    print("confusion (default; rows true, columns oracle; other, furniture, wall, opening):")
    print(np.array(out["settings"]["default"]["confusion"]))
    print(f"{time.perf_counter() - t0:.1f} s")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
