"""Run the checks in order, print PASS / FAIL per check and write the JSON report."""

from __future__ import annotations

import json
import logging
import time
import traceback
from typing import Any, Callable, Dict, List, Optional, Tuple

import torch

from .checks_infer import check_11_infer_black, check_12_infer_adapter_oracle, check_13_infer_folder
from .checks_lora import check_14_lora
from .checks_model import check_1_detect, check_2_black, check_3_colour, check_4_train, check_5_generate
from .checks_state import check_6_unwrap, check_7_freezing, check_8_auto, check_9_adapter_io, check_10_bf16
from .context import CheckFailed, Ctx
from .env import build_host, environment, import_spatiallm, parse_args, point_config

# run order: 10 casts the shared host to bfloat16, so it runs last
CHECKS: List[Tuple[str, str, Callable[[Ctx], str]]] = [
    ("1", "wrap() auto-detects the adapter", check_1_detect),
    ("2", "all-black input == unwrapped logits", check_2_black),
    ("3", "coloured input changes the projector input", check_3_colour),
    ("4", "training forward + backward", check_4_train),
    ("5", "generate with coloured point_clouds", check_5_generate),
    ("6", "unwrap restores state dict, hooks, logits", check_6_unwrap),
    ("7", "SpatialLM freezing recipes keep rgbb trainable", check_7_freezing),
    ("8", "auto prototype mode; batched vs separate", check_8_auto),
    ("9", "save_adapter / wrap(adapter=) round trip", check_9_adapter_io),
    ("11", "infer on a SpatialLM checkpoint folder, black, --compat", check_11_infer_black),
    ("12", "infer --adapter + --layout oracle, single file", check_12_infer_adapter_oracle),
    ("13", "infer on a folder of clouds and oracle layouts", check_13_infer_folder),
    ("14", "apply_lora + train step + bundle round trip", check_14_lora),
    ("10", "bfloat16 host (plugin stays float32)", check_10_bf16),
]


def _fail_early(what: str, e: BaseException, hint: str) -> int:
    print(f"FAIL  0  {what}: {type(e).__name__}: {e}{hint}")
    traceback.print_exc()
    print("0 passed, 1 failed")
    return 1


def _enable_compat(args, device: torch.device, flash: bool, notes: List[str]):
    """spatiallm_rgbb.compat for this run (not with --no-compat; without the Sonata fix under --flash on)."""
    from spatiallm_rgbb import compat

    if args.no_compat:
        return None
    skip = {n.strip() for n in args.compat_skip.split(",") if n.strip()}
    unknown = skip - {f.name for f in compat.FIXES}
    if unknown:
        known = [f.name for f in compat.FIXES]
        raise SystemExit(f"--compat-skip: unknown fix name(s) {sorted(unknown)}; known: {known}")
    names = [f.name for f in compat.FIXES if f.name not in skip and not (flash and f.name == "sonata_no_flash")]
    session = compat.enable(device, fixes=names)
    notes.extend(f"compat {n}: {m}" for n, m in zip(session.applied, session.messages))
    return session


def _run_checks(ctx: Ctx, only: Optional[set]) -> List[Dict[str, Any]]:
    results = []
    for num, title, fn in CHECKS:
        if only and num not in only:
            continue
        t = time.time()
        try:
            detail = fn(ctx)
            status = "PASS"
        except CheckFailed as e:
            status, detail = "FAIL", str(e)
        except Exception as e:  # noqa: BLE001
            status, detail = "FAIL", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"
        finally:
            try:
                ctx.unwrap_if_wrapped()
            except Exception as e:  # noqa: BLE001
                print(f"   (cleanup after check {num} failed: {e})")
        dt = time.time() - t
        results.append({"check": num, "title": title, "status": status, "detail": detail, "seconds": round(dt, 2)})
        print(f"{status}  {num}  {title}: {detail}  [{dt:.1f}s]", flush=True)
    return results


def main(argv=None) -> int:
    """The checker's entry point (see benchmarks/check_real_spatiallm.py); exit status 0 when every check passed."""
    logging.basicConfig(level=logging.WARNING, format="   %(levelname)s %(name)s: %(message)s")
    args = parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    spl = import_spatiallm(args.spatiallm_src)
    import spatiallm_rgbb  # noqa: F401  (fail early with a clear error if the plugin is missing)

    del spatiallm_rgbb

    device = torch.device("cuda" if (args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()))
                          else "cpu")
    has_flash = getattr(spl.sonata, "flash_attn", None) is not None
    flash = {"on": True, "off": False}.get(args.flash, has_flash and device.type == "cuda")
    env = environment(spl)
    print("== environment")
    for k, v in env.items():
        print(f"   {k}: {v}")
    notes: List[str] = []
    session = _enable_compat(args, device, flash, notes)
    if device.type == "cpu" and torch.get_num_threads() > 1 and session is None:
        notes.append(f"WARNING: {torch.get_num_threads()} torch threads without compat; spconv's CPU build is "
                     "wrong with more than 1")
    for n in notes:
        print(f"   note: {n}")
    pc = point_config(args)
    t0 = time.time()
    try:
        try:
            host = build_host(spl, pc, device, args.seed, args.projector, force_no_flash=not flash and has_flash)
        except Exception as e:  # noqa: BLE001
            hint = (" (SpatialLM builds Sonata with its default enable_flash=True: install flash_attn, or run with "
                    "spatiallm_rgbb.compat, i.e. without --no-compat)" if "flash_attn" in str(e) else "")
            return _fail_early("build SpatialLMQwenForCausalLM", e, hint)
        print(f"== host: {type(host).__module__}.{type(host).__name__}, "
              f"{sum(p.numel() for p in host.parameters())} parameters, device {device}, flash {flash}, "
              f"attention {host.config._attn_implementation}, built in {time.time() - t0:.1f}s")
        try:
            ctx = Ctx(args, spl, host, pc, flash, device)
        except Exception as e:  # noqa: BLE001
            hint = (" (on CPU this is spconv's CUDA-only fused bias: keep spatiallm_rgbb.compat's spconv_cpu_bias on)"
                    if "act and bias" in str(e) else "")
            return _fail_early("reference forward of the unwrapped host", e, hint)
        print(f"== scenes: {ctx.numbers['scene_points']} points, scene A groups {ctx.numbers['scene_a_group_counts']}")
        results = _run_checks(ctx, set(args.only.split(",")) if args.only else None)
        if hasattr(ctx, "infer_setup"):
            ctx.infer_setup.close()
    finally:
        if session is not None:
            session.close()
    passed = sum(r["status"] == "PASS" for r in results)
    failed = len(results) - passed
    print(f"{passed} passed, {failed} failed")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"environment": env, "notes": notes, "point_config": pc, "device": str(device), "flash": flash,
                       "results": results, "numbers": ctx.numbers}, f, indent=2, default=str)
    return 0 if failed == 0 else 1
