"""The evidence's GPU run in one command (issue 19, item 4): tier 1 (the interface read-out) and tier 2 (an LLM host
on fresh scenes), 3 seeds, bf16 autocast, a larger host than the CPU runs, sized for under 10 minutes on one H100.

    python benchmarks/evidence_gpu.py --device cuda                  # the run; writes docs/bench/evidence/gpu/
    python benchmarks/evidence_gpu.py --tiny --device cpu --out /tmp/ev   # the same code path in seconds (the test)

Tier 1 runs through the ``readout`` module's entry point ``run_readout(cfg, device=..., log=...)``
(``spatiallm_rgbb/bench/readout*.py``); where that module is not installed the run does tier 2 only and says so in
``evidence.json`` (``tier1.status``). Tier 2 is :func:`spatiallm_rgbb.bench.llm.run_llm` with one process per seed
on the one GPU (the small host leaves it mostly idle), arms started only while the slowest arm so far still fits
the time budget (``--budget_min``, the arms left out are listed). Output (``--out``, default
``docs/bench/evidence/gpu``): ``evidence.json`` (``device_name`` = ``torch.cuda.get_device_name``, ``tier1``,
``tier2`` = tier 2's ``llm.json`` content, ``wall_time_s``, ``command``), ``llm.md`` and ``llm_loss.png`` of tier 2;
the scratch files (scenes, checkpoints, decoded text) go to ``--work`` (default ``/tmp/rgbb_evidence_gpu``) and
finished arms there are reused on a rerun.
"""

from __future__ import annotations

import argparse
import glob
import importlib
import json
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

ROOT = Path(__file__).resolve().parents[1]

# tier 2 at GPU size: a 4x wider / deeper LLM than the CPU runs' 96 x 3 and a twice-as-wide 4-stage encoder;
# 600 steps x batch 8 = 4800 fresh scenes per arm and seed (14 400 per arm over the 3 seeds)
GPU_LLM = dict(hidden_size=256, intermediate_size=768, num_hidden_layers=4, num_attention_heads=4,
               num_key_value_heads=2)
GPU_POINT = dict(stride=(2, 2, 2), enc_depths=(1, 1, 1, 1), enc_channels=(32, 64, 128, 128), enc_num_head=(2, 4, 8, 8),
                 enc_patch_size=(64, 64, 64, 64))
GPU_TIER2 = dict(steps=600, batch_size=8, learning_rate=1e-3, warmup_steps=30, warm_steps=400, test_scenes=24,
                 floor_scenes=24, seeds=(0, 1, 2), workers=4, save_every=0, llm_overrides=GPU_LLM,
                 point_overrides=GPU_POINT)
TINY_TIER2 = dict(steps=2, batch_size=1, warmup_steps=1, warm_steps=2, test_scenes=3, floor_scenes=2, seeds=(0,),
                  workers=0, save_every=0, max_new_tokens=6, llm_overrides={}, point_overrides={})


# tier 1 (the readout module's BenchConfig readout_* fields): the same reading scenes and encoder as tier 2
GPU_TIER1 = dict(n_scenes=480, split=(0.75, 0.05, 0.2), readout_steps=1000, readout_seeds=(0, 1, 2),
                 readout_test_scenes=48, jobs=6, threads=2, point_overrides=GPU_POINT)
TINY_TIER1 = dict(n_scenes=10, split=(0.7, 0.0, 0.3), readout_steps=2, readout_seeds=(0,),
                  readout_variants=("raw", "rgbb_noshift"), readout_test_scenes=3, jobs=1, threads=1,
                  point_overrides={})


def find_readout():
    """The tier-1 module (``spatiallm_rgbb.bench.readout*`` with ``run_readout``), or None."""
    pkg = importlib.import_module("spatiallm_rgbb.bench")
    for path in sorted(glob.glob(str(Path(pkg.__file__).parent / "readout*.py"))):
        mod = importlib.import_module(f"spatiallm_rgbb.bench.{Path(path).stem}")
        if hasattr(mod, "run_readout"):
            return mod
    return None


def tier1_config(args):
    """The BenchConfig tier 1 runs with (reading scenes with invisible openings, num_bins 320)."""
    from spatiallm_rgbb.bench.config import BenchConfig

    knobs = dict(TINY_TIER1 if args.tiny else GPU_TIER1)
    if args.seeds:
        knobs["readout_seeds"] = tuple(args.seeds)
    if args.tier1_steps:
        knobs["readout_steps"] = args.tier1_steps
    return BenchConfig(out_dir=str(Path(args.work) / "tier1"), scene_preset="reading",
                       scene_overrides={"invisible_openings": True}, num_bins=320, readout=True, **knobs)


def run_tier1(args, device: str, log) -> Dict[str, Any]:
    mod = find_readout()
    if mod is None:
        return {"status": "not run: no spatiallm_rgbb/bench/readout*.py with run_readout in this checkout"}
    from spatiallm_rgbb.bench.config import BenchConfig

    if not hasattr(BenchConfig(), "readout_steps"):
        return {"status": f"not run: {mod.__name__}.run_readout found but BenchConfig has no readout_* fields"}
    cfg = tier1_config(args)
    t0 = time.perf_counter()
    result = mod.run_readout(cfg, device=device, log=log)
    out = Path(args.out)
    for path in (result.get("report") or {}).values():  # tier 1's markdown / plot beside tier 2's
        if path and Path(path).is_file():
            shutil.copy(path, out / Path(path).name)
    return {"status": "ok", "module": mod.__name__, "wall_time_s": time.perf_counter() - t0, "result": result}


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", help="cuda (the run) or cpu (with --tiny: the test)")
    p.add_argument("--tiny", action="store_true", help="tiny sizes: the same code path in seconds")
    p.add_argument("--out", default=str(ROOT / "docs" / "bench" / "evidence" / "gpu"), help="report folder")
    p.add_argument("--work", default="/tmp/rgbb_evidence_gpu", help="scratch folder (reused on a rerun)")
    p.add_argument("--budget_min", type=float, default=9.0, help="stop starting tier-2 arms past this (minutes)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="model seeds (default 0 1 2; tiny: 0)")
    p.add_argument("--steps", type=int, default=None, help="tier-2 training steps per arm")
    p.add_argument("--tier2_only", action="store_true", help="skip tier 1")
    p.add_argument("--tier1_steps", type=int, default=None, help="tier-1 read-out steps per run")
    args = p.parse_args(argv)

    import torch

    from spatiallm_rgbb.bench.llm import LLMConfig, run_llm

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        p.error("--device cuda but torch.cuda.is_available() is False (use --tiny --device cpu to test)")
    t_start = time.perf_counter()
    command = "python benchmarks/evidence_gpu.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None
                                                                                      else sys.argv[1:]))
    log = lambda s: print(s, flush=True)  # noqa: E731
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tier1 = {"status": "not run: --tier2_only"} if args.tier2_only else run_tier1(args, args.device, log)
    log(f"[tier 1] {tier1['status']}")
    knobs = dict(TINY_TIER2 if args.tiny else GPU_TIER2)
    if args.seeds:
        knobs["seeds"] = tuple(args.seeds)
    if args.steps:
        knobs["steps"] = args.steps
    cfg = LLMConfig(out_dir=str(Path(args.work) / "tier2"), report_dir=str(out), threads=1 if args.tiny else 2,
                    **knobs)
    budget = args.budget_min * 60 - (time.perf_counter() - t_start)
    tier2 = run_llm(cfg, device=args.device, log=log, command=command, budget_s=budget,
                    parallel_seeds=not args.tiny)
    device_name = (torch.cuda.get_device_name(torch.device(args.device)) if args.device.startswith("cuda")
                   else "cpu: " + tier2["machine"]["cpu"])
    evidence = {"device_name": device_name, "device": args.device, "tiny": bool(args.tiny), "tier1": tier1,
                "tier2": tier2, "wall_time_s": time.perf_counter() - t_start, "command": command}
    (out / "evidence.json").write_text(json.dumps(evidence, indent=2, sort_keys=True, default=str) + "\n")
    log(f"done in {evidence['wall_time_s'] / 60:.1f} min on {device_name}; {out / 'evidence.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
