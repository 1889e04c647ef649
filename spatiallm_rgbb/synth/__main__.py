"""``spatiallm-rgbb synth OUT_DIR --scenes N --seed S [--tiny] [--overwrite]``: write a synthetic dataset.

Also ``python -m spatiallm_rgbb.synth ...``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from .config import SceneConfig
from .dataset import existing_dataset, write_dataset


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``synth`` options to a parser."""
    p.add_argument("out_dir", help="output folder (pcd/, layout/, labels/, split and metadata files)")
    p.add_argument("--scenes", type=int, default=100, help="number of scenes")
    p.add_argument("--seed", type=int, default=0, help="dataset seed")
    p.add_argument("--tiny", action="store_true", help="small single-room scenes (~3-5k points)")
    p.add_argument("--points_per_m2", type=float, default=None, help="surface density (default: the preset's)")
    p.add_argument("--split", type=float, nargs=3, default=(0.7, 0.15, 0.15), metavar=("TRAIN", "VAL", "TEST"),
                   help="train / val / test fractions")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    return p


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``synth`` subcommand to an argparse subparsers object; dispatch with :func:`run`."""
    p = subparsers.add_parser("synth", help="write a seeded synthetic dataset", description=__doc__)
    return add_arguments(p)


PROG = "spatiallm-rgbb synth"


def _error(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return 2


def run(a: argparse.Namespace) -> int:
    """Write the dataset; prints a summary; returns 0, or 2 on bad input (one ``error:`` line naming the flag)."""
    cfg = SceneConfig.tiny() if a.tiny else SceneConfig.default()
    if a.points_per_m2 is not None:
        try:
            cfg = cfg.replace(points_per_m2=a.points_per_m2)
        except ValueError as exc:
            return _error(f"--points_per_m2 {a.points_per_m2}: {exc}")
    if a.scenes < 1:
        return _error(f"--scenes must be a positive number of scenes, got {a.scenes}")
    if a.seed < 0:
        return _error(f"--seed must be a non-negative integer, got {a.seed}")
    if os.path.exists(a.out_dir) and not os.path.isdir(a.out_dir):
        return _error(f"output folder {a.out_dir!r} is an existing file; give a folder path")
    existing = existing_dataset(a.out_dir)
    if existing and not a.overwrite:
        return _error(f"{a.out_dir} already holds a dataset ({', '.join(p.name for p in existing)}); pass --overwrite "
                      "to replace it or choose an empty folder")
    t0 = time.perf_counter()
    try:
        rows = write_dataset(a.out_dir, a.scenes, a.seed, cfg, split=tuple(a.split), overwrite=a.overwrite)
    except (FileExistsError, ValueError) as exc:
        message = str(exc)
        if "split" in message:
            message = f"--split {' '.join(str(v) for v in a.split)}: {message}"
        return _error(message)
    n = sum(int(r["num_points"]) for r in rows)
    print(f"wrote {len(rows)} scenes ({n} points) to {a.out_dir} in {time.perf_counter() - t0:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Standalone entry: ``python -m spatiallm_rgbb.synth ...``."""
    from ..cliutils import apply_conventions

    p = argparse.ArgumentParser(prog="python -m spatiallm_rgbb.synth", description=__doc__)
    return run(apply_conventions(add_arguments(p)).parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
