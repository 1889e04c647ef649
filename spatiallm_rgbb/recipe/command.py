"""``spatiallm-rgbb train CONFIG.yaml [key=value ...]``: SpatialLM's fine-tuning recipe with the RGBB plugin on.

Runs SpatialLM's own tuner (``spatiallm.tuner.trainer.run_exp``: its datasets, template, augmentation, collator,
freezing flags, ``CustomSeq2SeqTrainer``, checkpoints, resume) with the plugin switched on in-process
(:mod:`.session`). The yaml is SpatialLM's, unchanged, plus an optional ``rgbb:`` block (:mod:`.options`).

Order of work, so bad input fails in seconds: the yaml and the ``rgbb:`` block; the ``deepspeed:`` stage (ZeRO-3
refused); every record of the datasets (:mod:`.preflight`); SpatialLM's tuner import; incomplete checkpoints set
aside (:mod:`.outputs`) and the resumed checkpoint's adapter config compared; then training, in this process or,
on SpatialLM's conditions (``FORCE_TORCHRUN=1`` or more than one device), relaunched under torchrun
(:mod:`.launch`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from typing import Any, Dict, List, Tuple

PROG = "spatiallm-rgbb train"


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train", help="fine-tune with SpatialLM's own recipe (its yaml, dataset and tuner) and the RGBB plugin on",
        description=__doc__.split("\n\n")[0] + "\n\nExample:\n  spatiallm-rgbb train configs/spatiallm_sft.yaml "
                    "max_steps=100 rgbb.semantic_source=oracle --spatiallm_src ~/SpatialLM",
    )
    p.add_argument("config", help="SpatialLM's training yaml (or json), e.g. configs/spatiallm_sft.yaml")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="SpatialLM's overrides (OmegaConf dotted keys), rgbb.KEY=VALUE for the rgbb block")
    p.add_argument("--spatiallm_src", default=None,
                   help="a SpatialLM source tree to import its tuner from (else the installed spatiallm, or "
                        "SPATIALLM_SRC)")
    p.add_argument("--compat", action="store_true",
                   help="opt-in fixes for SpatialLM's Sonata on CPU or without flash_attn (spatiallm_rgbb.compat), in "
                        "every rank")
    p.add_argument("--check_only", action="store_true",
                   help="check the yaml, the rgbb block and every dataset record, then stop")
    return p


def prepare(args: argparse.Namespace) -> Tuple[Dict[str, Any], Any, Any]:
    """Everything before the work (see the module docstring); returns ``(spl_args, options, tuner)``."""
    from .launch import check_deepspeed, import_tuner
    from .options import load_recipe_args
    from .outputs import set_aside_incomplete
    from .preflight import check_datasets, check_resume_config

    spl_args, options = load_recipe_args(args.config, args.overrides)
    if options.enabled:
        check_deepspeed(spl_args, base=os.path.dirname(os.path.abspath(args.config)))
    report = check_datasets(spl_args, options)
    if options.enabled and report.records:
        print(f"{PROG}: checked {report.records} record(s) of {', '.join(report.datasets) or 'no dataset'} "
              f"(semantic_source {options.semantic_source})", file=sys.stderr)
    tuner = import_tuner(args.spatiallm_src)
    output_dir = spl_args.get("output_dir")
    if options.enabled and output_dir and not spl_args.get("overwrite_output_dir") and not args.check_only \
            and _is_main_node():
        for old, new in set_aside_incomplete(output_dir):
            print(f"{PROG}: {old.name} was not completely written (no rgbb_checkpoint.json): renamed to {new.name}",
                  file=sys.stderr)
        check_resume_config(output_dir, options)
    return spl_args, options, tuner


def _is_main_node() -> bool:
    return os.environ.get("NODE_RANK", "0") in ("", "0")


def relaunch(args: argparse.Namespace, tuner: Any) -> int:
    """Run the same command under torchrun (SpatialLM's variables); returns torchrun's exit code."""
    from .launch import COMPAT_ENV, device_count, torchrun_command, with_source_on_path

    worker_args: List[str] = [args.config, *args.overrides]
    argv, env = torchrun_command(worker_args, os.environ, device_count())
    env = with_source_on_path(env, tuner.root if args.spatiallm_src or os.environ.get("SPATIALLM_SRC") else None)
    if args.compat:
        env[COMPAT_ENV] = "1"
    print(f"{PROG}: relaunching under torchrun: {' '.join(argv[1:])}", file=sys.stderr)
    return subprocess.run(argv, env=env).returncode


def run(args: argparse.Namespace) -> int:
    from .launch import device_count, needs_torchrun
    from .worker import train_here

    spl_args, options, tuner = prepare(args)
    if args.check_only:
        return 0
    if needs_torchrun(os.environ, device_count()):
        return relaunch(args, tuner)
    train_here(spl_args, options, tuner, compat=args.compat)
    return 0


__all__ = ["prepare", "register", "relaunch", "run"]
