#!/usr/bin/env python
"""Step time of ``spatiallm-rgbb train`` with the plugin on against SpatialLM's recipe unchanged (``rgbb.enabled=
false``), through the command, paired: the two arms alternate (A B A B ...) in one run of this script, on the same
tiny random-weight SpatialLM folder and create_dataset dataset (see tests/recipe_real.py).

    SPATIALLM_SRC=/path/to/SpatialLM python benchmarks/recipe_step_time.py [--pairs 2] [--steps 8] [--json out.json]

Per run: ``train_runtime / max_steps`` from SpatialLM's ``all_results.json`` (the Trainer's own clock: data loading,
mm_plugin, forward, backward, optimizer; no checkpoint inside the timed steps), and the CPU seconds (user + system)
of the whole command run (start-up and preflight included, nearly the same in both arms), which a shared machine
disturbs less than wall time. Prints each run, the per-pair wall ratio wrapped / unwrapped, the per-step extra CPU
of the wrapped arm and their medians.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Tuple

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import recipe_real as rr  # noqa: E402


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def one_run(world: Path, name: str, enabled: bool, steps: int) -> Tuple[float, float]:
    """``(wall s per step by the Trainer's clock, CPU s of the whole command run)``."""
    out = world / name
    cpu0 = _children_cpu()
    cfg = rr.write_sft_yaml(world / f"{name}.yaml", world / "model", world / "data", out,
                            rgbb={"enabled": enabled}, max_steps=steps, save_steps=10 ** 6, logging_steps=steps)
    proc = subprocess.run([sys.executable, "-m", "spatiallm_rgbb", "train", str(cfg), "--compat"],
                          env=rr.subprocess_env(), capture_output=True, text=True, cwd=str(world))
    if proc.returncode != 0:
        raise SystemExit(f"{name} failed:\n{proc.stderr[-3000:]}")
    return json.loads((out / "all_results.json").read_text())["train_runtime"] / steps, _children_cpu() - cpu0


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
            base, base_cpu = one_run(world, f"base{i}", False, args.steps)
            wrapped, wrapped_cpu = one_run(world, f"rgbb{i}", True, args.steps)
            extra_cpu = (wrapped_cpu - base_cpu) / args.steps
            rows.append({"pair": i, "unwrapped_s": base, "wrapped_s": wrapped, "ratio": wrapped / base,
                         "unwrapped_cpu_s": base_cpu, "wrapped_cpu_s": wrapped_cpu, "extra_cpu_s_per_step": extra_cpu})
            print(f"pair {i}: unwrapped {base:.2f} s/step, wrapped {wrapped:.2f} s/step, ratio {wrapped / base:.3f}; "
                  f"CPU of the whole run {base_cpu:.1f} / {wrapped_cpu:.1f} s ({extra_cpu:+.2f} s per step)",
                  flush=True)
    summary = {"steps": args.steps, "pairs": rows, "median_ratio": statistics.median(r["ratio"] for r in rows),
               "median_extra_cpu_s_per_step": statistics.median(r["extra_cpu_s_per_step"] for r in rows),
               "load_average": os.getloadavg(), "cpus": os.cpu_count()}
    print(f"median ratio wrapped / unwrapped: {summary['median_ratio']:.3f}; median extra CPU per step "
          f"{summary['median_extra_cpu_s_per_step']:+.2f} s (load average {summary['load_average']})")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
