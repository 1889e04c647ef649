#!/usr/bin/env python
"""Step time of ``spatiallm-rgbb train`` with the plugin on against SpatialLM's recipe unchanged (``rgbb.enabled=
false``), through the command, paired: the two arms alternate (A B A B ...) in one run of this script, on the same
tiny random-weight SpatialLM folder and create_dataset dataset (see tests/recipe_real.py).

    SPATIALLM_SRC=/path/to/SpatialLM python benchmarks/recipe_step_time.py [--pairs 2] [--steps 8] [--json out.json]

Per run: ``train_runtime / max_steps`` from SpatialLM's ``all_results.json`` (the Trainer's own clock: data loading,
mm_plugin, forward, backward, optimizer; no checkpoint inside the timed steps). Prints each run, the per-pair ratio
wrapped / unwrapped and its median.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import recipe_real as rr  # noqa: E402


def one_run(world: Path, name: str, enabled: bool, steps: int) -> float:
    out = world / name
    cfg = rr.write_sft_yaml(world / f"{name}.yaml", world / "model", world / "data", out,
                            rgbb={"enabled": enabled}, max_steps=steps, save_steps=10 ** 6, logging_steps=steps)
    proc = subprocess.run([sys.executable, "-m", "spatiallm_rgbb", "train", str(cfg), "--compat"],
                          env=rr.subprocess_env(), capture_output=True, text=True, cwd=str(world))
    if proc.returncode != 0:
        raise SystemExit(f"{name} failed:\n{proc.stderr[-3000:]}")
    return json.loads((out / "all_results.json").read_text())["train_runtime"] / steps


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=2)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    reason = rr.missing_reason()
    if reason:
        raise SystemExit(reason)
    with tempfile.TemporaryDirectory(prefix="recipe_step_time_") as tmp:
        world = Path(tmp)
        layouts = rr.build_dataset(world / "data", n=3)
        rr.build_model_folder(world / "model", layouts)
        rows = []
        for i in range(args.pairs):
            base = one_run(world, f"base{i}", False, args.steps)
            wrapped = one_run(world, f"rgbb{i}", True, args.steps)
            rows.append({"pair": i, "unwrapped_s": base, "wrapped_s": wrapped, "ratio": wrapped / base})
            print(f"pair {i}: unwrapped {base:.2f} s/step, wrapped {wrapped:.2f} s/step, ratio {wrapped / base:.3f}",
                  flush=True)
    summary = {"steps": args.steps, "pairs": rows, "median_ratio": statistics.median(r["ratio"] for r in rows),
               "load_average": os.getloadavg(), "cpus": os.cpu_count()}
    print(f"median ratio wrapped / unwrapped: {summary['median_ratio']:.3f} (load average {summary['load_average']})")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
