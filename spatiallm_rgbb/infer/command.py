"""``spatiallm-rgbb infer``: SpatialLM's inference script with a semantic source for the RGBB code.

Command line (the SpatialLM flags keep their names and defaults)::

    spatiallm-rgbb infer -p scene.ply -o scene.txt -m MODEL_DIR_OR_HUB_ID --adapter ADAPTER_DIR --labels labels.npy
    spatiallm-rgbb infer -p scenes/ -o layouts/ -m MODEL_DIR --adapter ADAPTER_DIR --layout gt_layouts/ --skip_existing

Per scene: read the cloud (open3d), the semantic source (at most one; for a folder of clouds, a folder holding
``<cloud stem>.<ext>`` per cloud: --labels .npy, --label_property, --layout .txt oracle, --masks .npz lifted 2D
masks, --target .npy/.npz), SpatialLM's cleanup and preprocessing carrying the groups, generate, decode to the
input frame, write SpatialLM's layout text atomically (a kill leaves the old or the new file, never half of one).

A scene that fails (unreadable PLY, bad source file) does not stop the others: every failure is reported at the
end and the exit code is 2. Ctrl-C stops cleanly; ``--skip_existing`` continues where a run stopped. Without
``--adapter`` the host runs unwrapped and no semantic source is allowed. ``--adapter`` is a ``save_adapter`` folder
or a LoRA bundle. Models whose type transformers does not know are registered by importing their package
(``spatiallm`` for SpatialLM, or ``--host_module``).
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

from ..atomic_io import atomic_write_text
from ..data.groups import parse_precedence
from ..data.preprocess import grid_size_for
from ..data.oracle import DEFAULT_BOX_MARGIN
from ..data.sources import SOURCE_KINDS, SemanticSource, scene_groups, source_file_for
from ..hub_ids import check_model_path
from ..layout.categories import ARKITSCENES_17, SPATIALLM_59
from ..models.errors import HostRegistrationError

PROG = "spatiallm-rgbb infer"
DEFAULT_MODEL = "manycore-research/SpatialLM-Llama-1B"  # SpatialLM's inference.py default
DEFAULT_CODE_TEMPLATE = "code_template.txt"
#: box categories ``-c`` accepts: SpatialLM's 59 (its ``--category`` choices) and ARKitScenes' 17
KNOWN_CATEGORIES: Tuple[str, ...] = tuple(dict.fromkeys(SPATIALLM_59 + ARKITSCENES_17))
INPUT_ERRORS = (ValueError, TypeError, OSError, HostRegistrationError)


@dataclass
class Job:
    """One scene to run: the cloud, where its layout goes, its semantic source."""

    cloud: str
    output: str
    source: SemanticSource


def scene_files(point_cloud: str) -> Tuple[List[str], bool]:
    """``-p``: the cloud files (one file, or a folder's ``*.ply`` sorted) and whether it was a folder."""
    if os.path.isfile(point_cloud):
        return [point_cloud], False
    if os.path.isdir(point_cloud):
        files = sorted(glob.glob(os.path.join(point_cloud, "*.ply")))
        if not files:
            raise FileNotFoundError(f"--point_cloud {point_cloud}: the folder holds no .ply files")
        return files, True
    raise FileNotFoundError(f"--point_cloud {point_cloud}: no such file or folder")


def output_path(output: str, cloud: str, folder_input: bool) -> str:
    """Where the layout of ``cloud`` goes: ``-o`` itself (a file path) or ``-o/<cloud stem>.txt``."""
    if os.path.splitext(output)[-1] and not os.path.isdir(output):
        if folder_input:
            raise ValueError(f"--output {output} looks like a file, but --point_cloud is a folder: give an output folder")
        return output
    return os.path.join(output, os.path.splitext(os.path.basename(cloud))[0] + ".txt")


def check_output_writable(path: str) -> None:
    """Fail before any work when the output's folder cannot be created or written."""
    folder = os.path.dirname(os.path.abspath(path))
    probe = folder
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.path.isdir(probe):
        raise NotADirectoryError(f"--output {path}: {probe} is a file, not a folder")
    if os.path.isdir(path):
        raise IsADirectoryError(f"--output {path}: is a folder; give a file path for a single point cloud")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise PermissionError(f"--output {path}: the folder {probe} is not writable")


def source_for(args: argparse.Namespace, cloud: str, folder_input: bool) -> SemanticSource:
    """The semantic source of one cloud from the flags (a folder's ``<cloud stem>`` file for a folder input)."""
    kinds = [k for k in SOURCE_KINDS if getattr(args, k, None)]
    if len(kinds) > 1:
        raise ValueError(f"give at most one semantic source, got {['--' + k for k in kinds]}")
    if not kinds:
        return SemanticSource()
    kind = kinds[0]
    if kind == "label_property":
        return SemanticSource(kind, None, args.label_map, args.label_property)
    path = getattr(args, kind)
    if folder_input:
        if not os.path.isdir(path):
            raise ValueError(f"--point_cloud is a folder, so --{kind} must be a folder of <cloud stem> files: {path}")
        path = source_file_for(path, kind, cloud)
    elif not os.path.isfile(path):
        raise FileNotFoundError(f"--{kind} {path}: no such file")
    return SemanticSource(kind, path, args.label_map, None, args.target_group, box_margin=args.box_margin)


def check_categories(categories: Sequence[str]) -> List[str]:
    """``-c`` names, each one a known box category (else a ValueError listing the known ones)."""
    unknown = [c for c in categories if c not in KNOWN_CATEGORIES]
    if unknown:
        raise ValueError(f"--category: unknown {unknown}; known categories: {', '.join(KNOWN_CATEGORIES)}")
    return list(categories)


def read_code_template(path: str, model_path: str) -> str:
    """``-t``: the file; the default ``code_template.txt`` falls back to the model folder's (or Hub snapshot's)."""
    candidates = [path]
    if path == DEFAULT_CODE_TEMPLATE and not os.path.isfile(path):
        if os.path.isdir(model_path):
            candidates.append(os.path.join(model_path, DEFAULT_CODE_TEMPLATE))
        else:
            candidates.append(_hub_file(model_path, DEFAULT_CODE_TEMPLATE))
    for c in candidates:
        if c and os.path.isfile(c):
            with open(c, "r", encoding="utf-8") as f:
                return f.read()
    if path != DEFAULT_CODE_TEMPLATE:
        raise FileNotFoundError(f"--code_template_file {path}: no such file")
    from . import loading  # deferred: torch / transformers only when a command runs

    loading._note(f"warning: no {DEFAULT_CODE_TEMPLATE} in the working folder or the model: the prompt carries no "
                  "reference code (SpatialLM models expect their code_template.txt; pass -t)")
    return ""


def _hub_file(repo_id: str, filename: str) -> Optional[str]:
    try:
        from transformers.utils import cached_file

        return cached_file(repo_id, filename, _raise_exceptions_for_missing_entries=False)
    except Exception:  # noqa: BLE001 - an optional lookup: any failure means "not there"
        return None


def plan(args: argparse.Namespace) -> List[Job]:
    """Every scene's cloud, output and source, all checked before the model is loaded."""
    check_model_path(args.model_path)  # before the code template lookup, which would ask the Hub
    files, folder_input = scene_files(args.point_cloud)
    jobs = [Job(f, output_path(args.output, f, folder_input), source_for(args, f, folder_input)) for f in files]
    for job in jobs[:1] if folder_input else jobs:
        check_output_writable(job.output)
    if not 0.0 < args.intensity <= 1.0:
        raise ValueError(f"--intensity must be in (0, 1], got {args.intensity}")
    if args.max_new_tokens < 1:
        raise ValueError(f"--max_new_tokens must be >= 1, got {args.max_new_tokens}")
    if args.num_beams < 1:
        raise ValueError(f"--num_beams must be >= 1, got {args.num_beams}")
    if not args.greedy and not (args.temperature > 0 and 0 < args.top_p <= 1 and args.top_k >= 0):
        raise ValueError(f"sampling needs --temperature > 0, --top_p in (0, 1] and --top_k >= 0, got "
                         f"{args.temperature}, {args.top_p}, {args.top_k} (or pass --greedy)")
    if args.label_map and not any(j.source.kind in ("labels", "label_property") for j in jobs):
        raise ValueError("--label_map applies to --labels or --label_property only")
    if args.adapter is None:  # an output_dir / checkpoint of `spatiallm-rgbb train` carries its adapter
        from .loading import trained_adapter

        found = trained_adapter(args.model_path)
        args.adapter = None if found is None else str(found)
    if args.adapter is None and any(j.source.kind for j in jobs):
        raise ValueError("a semantic source needs --adapter: without it the host has no RGBB adapter to read the code")
    return jobs


def run_scene(job: Job, model, tokenizer, args: argparse.Namespace, precedence, code_template: str) -> str:
    """Read, colour, predict and write one scene; returns the summary line."""
    from ..data.ply import read_point_cloud
    from . import loading, scene  # deferred: torch / transformers only when a command runs

    num_bins = loading.num_bins_of(model)
    cloud = read_point_cloud(
        job.cloud,
        label_property=job.source.label_property if job.source.kind == "label_property" else None,
        labels_path=job.source.path if job.source.kind == "labels" else None,
    )
    groups, notes = scene_groups(cloud, job.source, grid_size_for(num_bins), precedence)
    result = scene.predict_layout(
        model, tokenizer, cloud.points, cloud.colors, groups,
        cleanup=not args.no_cleanup, voxel_rule=args.voxel_rule, precedence=precedence,
        intensity=args.intensity, where=job.cloud,
        detect_type=args.detect_type, categories=args.category, code_template=code_template,
        top_k=args.top_k, top_p=args.top_p, temperature=args.temperature, num_beams=args.num_beams,
        seed=args.seed, max_new_tokens=args.max_new_tokens, do_sample=not args.greedy,
    )
    os.makedirs(os.path.dirname(os.path.abspath(job.output)), exist_ok=True)
    atomic_write_text(job.output, result.text)
    for note in notes + result.notes:
        loading._note(f"warning: {job.cloud}: {note}")
    c = result.group_counts
    return (f"{job.cloud} -> {job.output}: {len(result.layout.entities())} entities "
            f"(input voxels: furniture {c[1]}, wall {c[2]}, opening {c[3]}, other {c[0]})")


def _error(message: str) -> None:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run ``infer`` from parsed arguments.

    Returns:
        0 when every scene was written (or skipped), 2 on bad input or when any scene failed (each failure one
        ``error:`` line on stderr, at the end), 130 on Ctrl-C.
    """
    try:
        check_model_path(args.model_path)  # before torch / transformers are imported: a missing folder in a second
    except FileNotFoundError as exc:
        _error(str(exc))
        return 2
    from tqdm import tqdm

    from .. import compat  # deferred: torch / transformers only when a command runs
    from . import loading

    done = 0
    session = None
    try:
        device = loading.resolve_device(args.device)
        if getattr(args, "compat", False):
            session = compat.enable(device)  # undone in the finally below
        categories = check_categories(args.category)
        precedence = parse_precedence(args.precedence)
        jobs = plan(args)
        todo = [j for j in jobs if not (args.skip_existing and os.path.isfile(j.output))]
        if len(todo) < len(jobs):
            loading._note(f"{PROG}: --skip_existing: {len(jobs) - len(todo)} of {len(jobs)} layouts exist, skipped")
        if not todo:
            return 0
        code_template = read_code_template(args.code_template_file, args.model_path)
        model, tokenizer = loading.load_model(args.model_path, args.adapter, args.inference_dtype, args.device,
                                              host_module=args.host_module)
        args.category = categories
        failures: List[Tuple[str, str]] = []
        for job in tqdm(todo, desc="infer", file=sys.stderr, disable=len(todo) == 1):
            try:
                tqdm.write(run_scene(job, model, tokenizer, args, precedence, code_template), file=sys.stderr)
                done += 1
            except INPUT_ERRORS as exc:
                failures.append((job.cloud, str(exc)))
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; {done} layout(s) written (rerun with --skip_existing to continue)",
              file=sys.stderr)
        return 130
    except INPUT_ERRORS as exc:
        _error(str(exc))
        return 2
    finally:
        if session is not None:
            session.close()
    for cloud, message in failures:
        _error(message if cloud in message else f"{cloud}: {message}")
    if failures and len(todo) > 1:
        _error(f"{len(failures)} of {len(todo)} scenes failed; the other {len(todo) - len(failures)} layouts were written")
    return 2 if failures else 0


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``infer`` options to a parser."""
    p.add_argument("-p", "--point_cloud", required=True, help="a point cloud file or a folder of .ply files")
    p.add_argument("-o", "--output", required=True, help="output layout .txt file, or a folder for several")
    p.add_argument("-m", "--model_path", default=DEFAULT_MODEL,
                   help="the model: a save_pretrained folder or a Hub id (offline, the local HF cache serves)")
    p.add_argument("--host_module", default=None,
                   help="package to import first that registers the model type with transformers "
                        "(default: spatiallm for SpatialLM models)")
    p.add_argument("--adapter", help="save_adapter folder or LoRA bundle to apply (required by a semantic source)")
    p.add_argument("-d", "--detect_type", default="all", choices=["all", "arch", "object"],
                   help="all: wall, door, window, box; arch: wall, door, window; object: box")
    p.add_argument("-c", "--category", nargs="+", default=[],
                   help="box categories to detect (SpatialLM's 59 or ARKitScenes' 17 names); default: all")
    p.add_argument("-t", "--code_template_file", default=DEFAULT_CODE_TEMPLATE,
                   help="the prompt's reference code; if the default is missing here, the model folder's is used")
    p.add_argument("--top_k", type=int, default=10, help="top-k filtering")
    p.add_argument("--top_p", type=float, default=0.95, help="nucleus filtering")
    p.add_argument("--temperature", type=float, default=0.6, help="sampling temperature")
    p.add_argument("--num_beams", type=int, default=1, help="beam search width")
    p.add_argument("--greedy", action="store_true", help="greedy decoding instead of sampling")
    p.add_argument("--seed", type=int, default=-1, help="seed per scene; negative: no seeding")
    p.add_argument("--max_new_tokens", type=int, default=4096, help="most tokens generated per scene")
    p.add_argument("--inference_dtype", default="auto",
                   help="float32, bfloat16, float16 or auto (bfloat16 on CUDA, float32 on CPU)")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:INDEX or auto")
    p.add_argument("--no_cleanup", action="store_true", help="skip SpatialLM's cleanup of the cloud")
    p.add_argument("--compat", action="store_true",
                   help="opt-in fixes for SpatialLM's Sonata on CPU or without flash_attn (spatiallm_rgbb.compat): "
                        "each applies only where needed and says so in one warning line")
    p.add_argument("--skip_existing", action="store_true",
                   help="skip scenes whose output layout exists (continue an interrupted run)")
    src = p.add_argument_group("semantic source (at most one; a folder of <cloud stem> files for a folder input)")
    src.add_argument("--labels", help="per-point labels .npy (class names or integer ids)")
    src.add_argument("--label_property", help="per-point label property of the PLY")
    src.add_argument("--label_map", help="JSON {class name or id: group or class name}, or 'groups'")
    src.add_argument("--layout", help="oracle source: a metric layout .txt in the cloud's frame")
    src.add_argument("--masks", help="lifted 2D masks: .npz with point_map, valid, furniture, wall, opening")
    src.add_argument("--target", help="target-only: .npy point indices / bool mask, or .npz point_map + mask")
    src.add_argument("--target_group", default="furniture", choices=["furniture", "wall", "opening"],
                     help="the target's colour")
    src.add_argument("--precedence", default="opening,furniture,wall", help="overlap / tie precedence, highest first")
    src.add_argument("--box_margin", type=float, default=DEFAULT_BOX_MARGIN,
                     help="--layout oracle: metres added to each box half-extent (scanned surfaces lie just outside)")
    src.add_argument("--voxel_rule", default="majority", choices=["majority", "precedence", "kept"],
                     help="how a voxel's code is chosen")
    src.add_argument("--intensity", type=float, default=1.0, help="code intensity s in (0, 1]")
    return p


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``infer`` subcommand to an argparse subparsers object; dispatch with :func:`run`."""
    p = subparsers.add_parser("infer", help="predict layouts with a SpatialLM-style host and an RGBB adapter",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Standalone entry: ``python -m spatiallm_rgbb.infer ...``."""
    parser = add_arguments(argparse.ArgumentParser(prog=PROG, description=__doc__,
                                                   formatter_class=argparse.RawDescriptionHelpFormatter))
    return run(parser.parse_args(argv))
