"""``python -m spatiallm_rgbb.synth OUT_DIR --scenes N --seed S [--tiny] [--overwrite]``: write a dataset."""

from __future__ import annotations

import argparse
import sys
import time

from .config import SceneConfig
from .dataset import write_dataset


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m spatiallm_rgbb.synth", description=__doc__)
    p.add_argument("out_dir")
    p.add_argument("--scenes", type=int, default=100, help="number of scenes (default 100)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    p.add_argument("--tiny", action="store_true", help="small single-room scenes (~3-5k points)")
    p.add_argument("--points-per-m2", type=float, default=None, help="surface density (default: the preset's)")
    p.add_argument("--split", type=float, nargs=3, default=(0.7, 0.15, 0.15), metavar=("TRAIN", "VAL", "TEST"))
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    cfg = SceneConfig.tiny() if a.tiny else SceneConfig.default()
    if a.points_per_m2 is not None:
        try:
            cfg = cfg.replace(points_per_m2=a.points_per_m2)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    try:
        rows = write_dataset(a.out_dir, a.scenes, a.seed, cfg, split=tuple(a.split), overwrite=a.overwrite)
    except (FileExistsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    n = sum(int(r["num_points"]) for r in rows)
    print(f"wrote {len(rows)} scenes ({n} points) to {a.out_dir} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
