"""``spatiallm-rgbb bench``: the synthetic ablation benchmark in one command.

    spatiallm-rgbb bench --quick                     # smoke run, a few minutes
    spatiallm-rgbb bench --out docs/bench/real       # the real run (see docs/bench/README.md for its cost)
    spatiallm-rgbb bench --data my_scenes --variants raw full   # the same ablation on your own folder

A data folder of your own needs the synthetic layout: ``pcd/<id>.ply``, ``layout/<id>.txt`` (metric SpatialLM
layout), ``labels/<id>.npy`` (per-point group ids 0 other, 1 furniture, 2 wall, 3 opening), ``split.csv``
(``scene_id,split``) and optionally ``metadata.csv`` (``id``, ``num_points`` for the low-support slice).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from typing import List, Optional

from ..cliutils import apply_conventions
from .config import BenchConfig
from .variants import VARIANTS


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``bench`` subcommand to ``subparsers``."""
    p = subparsers.add_parser(
        "bench",
        help="synthetic ablation benchmark: train/evaluate every variant (raw, RGBB, full, controls, Utonia swap)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="smoke run (few scenes, few steps, one seed): a few minutes")
    p.add_argument("--out", default=None, help="results folder (default rgbb_bench, or rgbb_bench_quick with --quick)")
    p.add_argument("--data", default=None, help="an existing scene folder to use instead of generating one")
    p.add_argument("--scenes", type=int, default=None, help="number of scenes to generate")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="model seeds (multi-seed rows use all)")
    p.add_argument("--variants", nargs="+", default=None, choices=[v.name for v in VARIANTS], metavar="NAME",
                   help=f"variants to run (default all): {' '.join(v.name for v in VARIANTS)}")
    p.add_argument("--steps", type=int, default=None, help="training steps per variant")
    p.add_argument("--pretrain_steps", type=int, default=None,
                   help="raw-input pretraining steps of the shared host per encoder (0: variants train from scratch)")
    p.add_argument("--batch_size", type=int, default=None, help="training batch size (default: the preset's)")
    p.add_argument("--num_bins", type=int, default=None, help="host num_bins (grid and layout bins: 32 m / num_bins)")
    p.add_argument("--max_test_scenes", type=int, default=None, help="evaluate only the first test scenes (default: the preset's)")
    p.add_argument("--max_new_tokens", type=int, default=None, help="greedy decoding budget per scene (default: from the answers' lengths)")
    p.add_argument("--jobs", type=int, default=None, help="parallel worker processes (default 1)")
    p.add_argument("--threads", type=int, default=None, help="torch threads per process (default 1)")
    p.add_argument("--lr", type=float, default=None, help="learning rate (every variant)")
    p.add_argument("--no_controls", action="store_true", help="skip the inference-only controls")
    p.add_argument("--intensities", type=float, nargs="+", default=None,
                   help="code intensities of the inference-only intensity sweep (default 0.75 0.5 0.25)")
    p.add_argument("--target", choices=("all", "arch", "walls"), default=None,
                   help="answer target: all (walls, doors, windows, boxes), arch (no boxes) or walls (walls only)")
    p.add_argument("--scene_preset", choices=("tiny", "default", "reading"), default=None,
                   help="scene generator preset (reading: wide rooms at a random offset after the shift)")
    p.add_argument("--scene_overrides", type=_json_object, default=None, metavar="JSON",
                   help='SceneConfig overrides as a JSON object, e.g. {"invisible_openings": true}')
    p.add_argument("--point_overrides", type=_json_object, default=None, metavar="JSON",
                   help='point encoder overrides as a JSON object, e.g. {"stride": [2, 2, 2]}')
    p.add_argument("--pretrain_lr", type=float, default=None, help="peak learning rate of the host pretraining")
    p.add_argument("--probe", action="store_true",
                   help="also run the mechanism probe (per-token door / window / furniture read-out, no LLM)")
    p.add_argument("--probe_steps", type=int, default=None, help="training steps of each probe read-out")
    p.add_argument("--probe_seeds", type=int, nargs="+", default=None, help="seeds of the probe")
    p.add_argument("--calibrate", action="store_true",
                   help="also run the calibration: one long run of the door task per arm (raw and RGBB by default), "
                        "evaluated every --calibration_every steps (door-line gap, wall-id accuracy, along-wall error, "
                        "attention on door tokens, door F1)")
    p.add_argument("--calibrate_only", action="store_true",
                   help="run the calibration (and the floors) only: no variants; the gate only with --pretrain_steps")
    p.add_argument("--calibration_steps", type=int, default=None, help="training steps per calibration arm (default 6000)")
    p.add_argument("--calibration_every", type=int, default=None, help="steps between calibration evaluations (default 1000)")
    p.add_argument("--calibration_variants", nargs="+", default=None, choices=[v.name for v in VARIANTS], metavar="NAME",
                   help="the calibration's arms (default raw rgbb_noshift)")
    p.add_argument("--readout", action="store_true",
                   help="run only the tier-1 interface read-out: encoder (+ plugin) + a structured set head trained "
                        "jointly per variant and seed, decoded to layout text and scored (<out>/readout/)")
    p.add_argument("--readout_steps", type=int, default=None, help="training steps per read-out run (default 800)")
    p.add_argument("--readout_seeds", type=int, nargs="+", default=None, help="seeds of the read-out (default 0 1 2)")
    p.add_argument("--readout_variants", nargs="+", default=None, choices=("raw", "rgbb_noshift", "full", "random_code"),
                   metavar="NAME", help="the read-out's variants (default raw rgbb_noshift full random_code)")
    p.add_argument("--readout_train_scenes", type=int, default=None, help="read-out: first training scenes (default all)")
    p.add_argument("--readout_test_scenes", type=int, default=None, help="read-out: first test scenes (default all)")
    p.add_argument("--device", default="cpu", help="read-out device: cpu or cuda (bf16 autocast on cuda)")
    p.add_argument("--gate_only", action="store_true",
                   help="pretrain the raw host and run the reading gate (and the probe with --probe), no variants")
    p.add_argument("--require_gate", action="store_true",
                   help="skip the LLM ablation when the pretrained raw host fails the reading gate")
    p.add_argument("--report_only", action="store_true", help="rebuild the report from finished tasks, train nothing")


def _json_object(text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r} ({exc})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {type(value).__name__}: {text!r}")
    return value


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    """The :class:`BenchConfig` the arguments describe (preset, then the given overrides)."""
    changes = {}
    for arg, name in (("data", "data_dir"), ("scenes", "n_scenes"), ("steps", "steps"), ("pretrain_steps", "pretrain_steps"),
                      ("batch_size", "batch_size"),
                      ("num_bins", "num_bins"), ("max_test_scenes", "max_test_scenes"),
                      ("max_new_tokens", "max_new_tokens"), ("jobs", "jobs"), ("threads", "threads"),
                      ("target", "target"), ("scene_preset", "scene_preset"), ("point_overrides", "point_overrides"),
                      ("pretrain_lr", "pretrain_learning_rate"), ("probe_steps", "probe_steps"),
                      ("calibration_steps", "calibration_steps"), ("calibration_every", "calibration_every"),
                      ("readout_steps", "readout_steps"), ("readout_train_scenes", "readout_train_scenes"),
                      ("readout_test_scenes", "readout_test_scenes")):
        value = getattr(args, arg, None)
        if value is not None:
            changes[name] = value
    if getattr(args, "lr", None) is not None:
        changes["learning_rate"] = args.lr
    if getattr(args, "no_controls", False):
        changes["run_controls"] = False
    if args.seeds is not None:
        changes["seeds"] = tuple(args.seeds)
    if getattr(args, "intensities", None) is not None:
        changes["intensities"] = tuple(args.intensities)
    if getattr(args, "probe_seeds", None) is not None:
        changes["probe_seeds"] = tuple(args.probe_seeds)
    if getattr(args, "scene_overrides", None) is not None:
        changes["scene_overrides"] = args.scene_overrides
    for arg in ("readout_seeds", "readout_variants"):
        if getattr(args, arg, None) is not None:
            changes[arg] = tuple(getattr(args, arg))
    if getattr(args, "calibration_variants", None) is not None:
        changes["calibration_variants"] = tuple(args.calibration_variants)
    for flag in ("probe", "require_gate", "calibrate", "readout"):
        if getattr(args, flag, False):
            changes[flag] = True
    if args.variants is not None:
        changes["variants"] = tuple(args.variants)
    if getattr(args, "gate_only", False):
        changes["variants"] = ()
    if getattr(args, "calibrate_only", False):
        changes["variants"] = ()
        changes["calibrate"] = True
    if args.quick:
        return BenchConfig.quick(out_dir=args.out or "rgbb_bench_quick", **changes)
    return BenchConfig.real(out_dir=args.out or "rgbb_bench", **changes)


PROG = "spatiallm-rgbb bench"


def run(args: argparse.Namespace) -> int:
    """Run the benchmark (or rebuild its report); 0 when every task finished, 1 otherwise."""
    from .run import rebuild_report, run_bench  # deferred: torch / transformers only when the command runs

    try:
        cfg = config_from_args(args)
    except ValueError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    argv = getattr(args, "_argv", None)
    if argv is not None:
        command = "spatiallm-rgbb bench " + " ".join(shlex.quote(a) for a in argv)
    else:  # called through the package CLI: sys.argv holds the whole command line
        command = "spatiallm-rgbb " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    if getattr(args, "readout", False):
        from .readout import run_readout

        try:
            result = run_readout(cfg, device=args.device, command=command.strip(), train=not args.report_only)
        except (FileNotFoundError, FileExistsError, ValueError, TypeError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"report: {result['report']['markdown']}")
        return 0
    if args.report_only:
        try:
            paths = rebuild_report(cfg, command=command.strip())
        except (FileNotFoundError, ValueError) as exc:
            print(f"{PROG}: error: {exc}", file=sys.stderr)
            return 2
        print(f"report: {paths['markdown']}")
        return 0
    try:
        bench = run_bench(cfg, command=command.strip())
    except (FileNotFoundError, FileExistsError, ValueError, TypeError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    failed = [t for t in bench["tasks"] if t.get("status") != "ok"]
    print(f"report: {bench['report']['markdown']}")
    return 1 if failed else 0


def main(argv: Optional[List[str]] = None) -> int:
    """``python -m spatiallm_rgbb.bench`` / ``examples/ablation_bench.py`` entry point."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="spatiallm-rgbb bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    apply_conventions(p)  # as the spatiallm-rgbb CLI: snake_case flags, hidden kebab-case aliases
    args = p.parse_args(argv)
    args._argv = argv
    return run(args)
