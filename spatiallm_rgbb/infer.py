"""``spatiallm-rgbb infer``: SpatialLM's inference script with a semantic source for the RGBB code.

Command line (the SpatialLM flags keep their names and defaults)::

    spatiallm-rgbb infer -p scene.ply -o scene.txt -m MODEL_DIR --adapter ADAPTER_DIR --labels labels.npy \\
        [--label_map map.json] [-d all|arch|object] [-c sofa chair ...] [--top_k 10 --top_p 0.95 \\
        --temperature 0.6 --num_beams 1] [--seed 0] [--max_new_tokens 4096] [--no_cleanup]
    spatiallm-rgbb infer -p scenes/ -o layouts/ -m MODEL_DIR --adapter ADAPTER_DIR --layout gt_layouts/

Per scene, as SpatialLM does: read the point cloud (open3d), clean it up (voxel downsample at the grid size +
statistical outlier removal; ``--no_cleanup`` skips it), preprocess (positive shift, colours to [-1, 1], grid
sampling at 32 m / num_bins), prompt, ``generate`` (one scene per call: SpatialLM's host decodes a batch of scenes
with different point-token counts wrongly after the first token), parse the layout text, undiscretize it and
translate it back to the input frame by the shift, write SpatialLM's layout text.

Added here, the semantic source (at most one), each per scene; for a folder of clouds give a folder holding
``<cloud stem>.<ext>`` for every cloud:

* ``--labels X.npy`` per-point labels (class names or ids; ``--label_map`` JSON or ``groups``), or
  ``--label_property NAME`` a per-point PLY property;
* ``--layout X.txt``: oracle groups from a metric layout in the cloud's frame;
* ``--masks X.npz``: 2D masks lifted through aligned point maps: arrays ``point_map`` (V, H, W, 3) metres,
  optional ``valid`` (V, H, W), ``furniture`` / ``wall`` / ``opening`` (V, H, W) bool, ``image`` (V, H, W, 3); the
  views are fused on the host grid and each cloud point takes the lifted group of its voxel (none: other);
* ``--target X.npy`` (point indices or an (N,) bool mask) or ``X.npz`` (``point_map`` (H, W, 3), ``mask``
  (H, W), optional ``valid``): target-only input, the target's points get ``--target_group``, the rest black.

Groups are computed on the points as read, carried through the cleanup (voxel majority) and the grid sampling
(``--voxel_rule``), scaled by ``--intensity``. Without ``--adapter`` the host runs unwrapped (no code columns) and
no semantic source is allowed. ``--adapter`` is a ``save_adapter`` folder or a LoRA bundle
(:func:`spatiallm_rgbb.train.lora.save_lora_bundle`).

Python: :func:`load_model`, :func:`scene_groups`, :func:`prepare_point_cloud`, :func:`generate_layout_text`,
:func:`prediction_to_layout`, :func:`predict_layout`.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

SOURCE_KINDS = ("labels", "label_property", "layout", "masks", "target")
_SOURCE_EXT = {"labels": (".npy",), "layout": (".txt",), "masks": (".npz",), "target": (".npy", ".npz")}
_REGISTERED: List[bool] = []


# ------------------------------------------------------------------------------------------------ model loading
def register_reference_host() -> None:
    """Register the reference host (``spatiallm_rgbb_reference``) with ``AutoConfig`` / ``AutoModelForCausalLM``."""
    if _REGISTERED:
        return
    from transformers import AutoConfig, AutoModelForCausalLM

    from .models.host import SpatialLMLikeConfig, SpatialLMLikeForCausalLM

    AutoConfig.register(SpatialLMLikeConfig.model_type, SpatialLMLikeConfig, exist_ok=True)
    AutoModelForCausalLM.register(SpatialLMLikeConfig, SpatialLMLikeForCausalLM, exist_ok=True)
    _REGISTERED.append(True)


def _resolve_device_dtype(device: str, dtype: str):
    import torch

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if dtype == "auto":
        dtype = "bfloat16" if str(device).startswith("cuda") else "float32"
    if dtype not in ("float32", "bfloat16", "float16"):
        raise ValueError(f"inference dtype must be float32, bfloat16, float16 or auto, got {dtype!r}")
    return torch.device(device), getattr(torch, dtype)


def load_model(model_path: str, adapter: Optional[str] = None, dtype: str = "auto", device: str = "auto"):
    """Load a host and its tokenizer from a local folder (``from_pretrained``), then the adapter, if any.

    Args:
        model_path: folder with ``config.json``, weights and tokenizer files (``save_pretrained`` output).
        adapter: a ``save_adapter`` folder (wrapped with :func:`spatiallm_rgbb.wrap`) or a LoRA bundle.
        dtype: ``float32``, ``bfloat16``, ``float16`` or ``auto`` (bfloat16 on CUDA, float32 on CPU).
        device: ``cpu``, ``cuda[:i]`` or ``auto``.

    Returns:
        ``(model, tokenizer)``; the model is in eval mode, its point encoder in float32.
    """
    import torch
    import transformers
    from packaging import version
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from .adapter_io import CONFIG_NAME

    root = Path(model_path)
    if not (root / "config.json").is_file():
        raise FileNotFoundError(f"{root / 'config.json'} not found: --model_path must be a local save_pretrained folder")
    register_reference_host()
    dev, torch_dtype = _resolve_device_dtype(device, dtype)
    dtype_kw = "dtype" if version.parse(transformers.__version__) >= version.parse("4.56") else "torch_dtype"
    tokenizer = AutoTokenizer.from_pretrained(str(root))
    model = AutoModelForCausalLM.from_pretrained(str(root), **{dtype_kw: torch_dtype})
    model.to(dev)
    if hasattr(model, "set_point_backbone_dtype"):
        model.set_point_backbone_dtype(torch.float32)
    elif hasattr(model, "point_backbone"):
        model.point_backbone.to(torch.float32)
    if adapter is not None:
        from .train.lora import is_lora_bundle, load_lora_bundle
        from .wrap import wrap

        if is_lora_bundle(adapter):
            model = load_lora_bundle(model, adapter)
        elif (Path(adapter) / CONFIG_NAME).is_file():
            wrap(model, adapter=adapter)
        else:
            raise FileNotFoundError(
                f"--adapter {adapter}: neither a save_adapter folder ({CONFIG_NAME}) nor a LoRA bundle (bundle.json)"
            )
        model.to(dev)
    model.eval()
    return model, tokenizer


def _host(model):
    from .train.callback import find_wrapped_host

    try:
        return find_wrapped_host(model)
    except ValueError:
        return model


def is_wrapped_model(model) -> bool:
    """Whether ``model`` (or the host inside a PEFT container) carries the RGBB adapter."""
    from .wrap import is_wrapped

    return any(is_wrapped(m) for m in model.modules())


def num_bins_of(model) -> int:
    """The host's ``config.point_config["num_bins"]``."""
    cfg = getattr(_host(model), "config", None)
    point_config = getattr(cfg, "point_config", None) or {}
    if "num_bins" not in point_config:
        raise ValueError("the model config has no point_config['num_bins'] (is it a SpatialLM-style host?)")
    return int(point_config["num_bins"])


# ------------------------------------------------------------------------------------------------ semantic sources
@dataclass
class SemanticSource:
    """One scene's semantic source.

    Attributes:
        kind: one of :data:`SOURCE_KINDS`, or None (every point black).
        path: the file (for ``label_property``: unused).
        label_map: for labels: a JSON path, a mapping, or ``"groups"``.
        label_property: the PLY property name for ``kind == "label_property"``.
        target_group: the active group of a target-only input.
    """

    kind: Optional[str] = None
    path: Optional[str] = None
    label_map: Any = None
    label_property: Optional[str] = None
    target_group: str = "furniture"


def _voxel_lookup(src_voxels: np.ndarray, src_values: np.ndarray, query_voxels: np.ndarray, default: int) -> np.ndarray:
    """Value of each query voxel among the source voxels (unique rows), ``default`` where absent."""
    both = np.concatenate([src_voxels, query_voxels], axis=0)
    _, inv = np.unique(both, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    table = np.full(int(inv.max()) + 1, default, dtype=np.int64)
    table[inv[: len(src_voxels)]] = src_values
    return table[inv[len(src_voxels):]]


def _load_npz(path: str) -> Dict[str, np.ndarray]:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except ValueError as exc:
        raise ValueError(f"{path}: not a plain npz archive ({exc})") from None


def lifted_groups(points: np.ndarray, path: str, voxel_size: float, precedence=None) -> Tuple[np.ndarray, List[str]]:
    """Groups of ``points`` from an npz of views lifted on a grid of ``voxel_size`` metres (module docstring)."""
    from .data.lift import View, lift_views

    arrays = _load_npz(path)
    if "point_map" not in arrays:
        raise ValueError(f"{path}: a masks archive needs 'point_map' (V, H, W, 3); it has {sorted(arrays)}")
    pm = arrays["point_map"]
    if pm.ndim == 3:
        arrays = {k: v[None] for k, v in arrays.items()}
        pm = arrays["point_map"]
    if pm.ndim != 4 or pm.shape[-1] != 3:
        raise ValueError(f"{path}: point_map must have shape (V, H, W, 3) or (H, W, 3), got {pm.shape}")
    unknown = sorted(set(arrays) - {"point_map", "valid", "furniture", "wall", "opening", "image"})
    if unknown:
        raise ValueError(f"{path}: unknown arrays {unknown}; expected point_map, valid, furniture, wall, opening, image")
    views = []
    for v in range(pm.shape[0]):
        views.append(View(
            point_map=pm[v],
            **{k: arrays[k][v] for k in ("valid", "furniture", "wall", "opening", "image") if k in arrays},
            name=f"{path} view {v}",
        ))
    lift = lift_views(views, voxel_size=voxel_size, precedence=precedence)
    query = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)
    groups = _voxel_lookup(lift.voxels, lift.groups, query, 0)
    hit = _voxel_lookup(lift.voxels, np.ones(len(lift.voxels), dtype=np.int64), query, 0).astype(bool)
    notes = [] if hit.all() else [
        f"{path}: {int((~hit).sum())} of {len(hit)} points lie in no lifted voxel ({voxel_size} m) and stay black"
    ]
    return groups, notes


def target_groups(points: np.ndarray, path: str, group: str, voxel_size: float) -> np.ndarray:
    """Target-only groups from an ``.npy`` of indices / bool mask or an ``.npz`` point map + mask."""
    from .data.target import target_groups_from_indices, target_groups_from_point_map

    n = int(np.asarray(points).shape[0])
    if path.endswith(".npz"):
        arrays = _load_npz(path)
        missing = [k for k in ("point_map", "mask") if k not in arrays]
        if missing:
            raise ValueError(f"{path}: a target archive needs 'point_map' and 'mask'; missing {missing}")
        return target_groups_from_point_map(points, arrays["point_map"], arrays["mask"], arrays.get("valid"),
                                            voxel_size=voxel_size, group=group)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"target file not found: {path}")
    idx = np.load(path, allow_pickle=False)
    if idx.dtype == bool and idx.ndim == 1 and idx.shape[0] != n:
        raise ValueError(f"{path}: target mask has {idx.shape[0]} entries for {n} points")
    try:
        return target_groups_from_indices(n, idx, group)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def scene_groups(cloud, source: SemanticSource, voxel_size: float, precedence=None) -> Tuple[Optional[np.ndarray], List[str]]:
    """(N,) int64 group ids of a read cloud (``CloudData``) from its source; ``(None, [])`` for no source.

    Returns:
        ``(groups, notes)``; notes are warnings to show (layout parse problems, unlifted points).
    """
    from .data.groups import labels_to_groups, load_label_map

    pts = cloud.points
    where = source.path or cloud.path or "point cloud"
    if source.kind is None:
        return None, []
    if source.kind in ("labels", "label_property"):
        lm = source.label_map
        if isinstance(lm, str) and lm != "groups":
            lm = load_label_map(lm)
        if cloud.labels is None:
            raise ValueError(f"{where}: no labels were read")
        return labels_to_groups(cloud.labels, lm, num_points=pts.shape[0], where=where), []
    if source.kind == "layout":
        from .data.oracle import oracle_from_text

        if not os.path.isfile(source.path):
            raise FileNotFoundError(f"layout file not found: {source.path}")
        with open(source.path, "r", encoding="utf-8") as f:
            text = f.read()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = oracle_from_text(pts, text, source=source.path, precedence=precedence)
        return res.groups, list(res.warnings)
    if source.kind == "masks":
        return lifted_groups(pts, source.path, voxel_size, precedence)
    if source.kind == "target":
        return target_groups(pts, source.path, source.target_group, voxel_size), []
    raise ValueError(f"unknown semantic source kind {source.kind!r}; expected one of {SOURCE_KINDS}")


# ------------------------------------------------------------------------------------------------ one scene
@dataclass
class PreparedScene:
    """The model input of one scene.

    Attributes:
        point_cloud: (1, M, 12) float32 tensor ``[grid, xyz, rgb, code]`` (or (1, M, 9) for an unwrapped host).
        offset: (3,) float64 metres subtracted by the positive shift (added back to the prediction).
        group_counts: voxels per group (other, furniture, wall, opening).
        num_points: points after the cleanup.
    """

    point_cloud: Any
    offset: np.ndarray
    group_counts: List[int]
    num_points: int


def prepare_point_cloud(
    points: np.ndarray,
    colors: Optional[np.ndarray],
    groups: Optional[np.ndarray],
    num_bins: int,
    with_codes: bool = True,
    cleanup: bool = True,
    voxel_rule: str = "majority",
    precedence=None,
    intensity: float = 1.0,
    where: str = "point cloud",
) -> PreparedScene:
    """SpatialLM's cleanup + preprocessing carrying the groups; rows with code columns when ``with_codes``.

    Args:
        points: (N, 3) metres; colors: (N, 3) 0..255 or None (black); groups: (N,) ids 0..3 or None (black).
        num_bins: the host's num_bins (grid 32 m / num_bins).
    """
    import torch

    from .data.preprocess import grid_size_for, preprocess_point_cloud

    if groups is not None and not with_codes:
        raise ValueError("a semantic source was given, but the model has no RGBB adapter to read it (pass --adapter)")
    pts, col, grp = np.asarray(points, dtype=np.float64), colors, groups
    if cleanup:
        from .data.ply import cleanup as do_cleanup

        res = do_cleanup(pts, grid_size_for(num_bins), colors=col, groups=grp, precedence=precedence, where=where)
        pts, col, grp = res.points, res.colors, res.groups
    pre = preprocess_point_cloud(pts, col, groups=grp, num_bins=num_bins, rule=voxel_rule, precedence=precedence,
                                 intensity=intensity, where=where)
    rows = pre.point_cloud if with_codes else pre.host_rows
    tensor = torch.as_tensor(np.ascontiguousarray(rows, dtype=np.float32))[None]
    return PreparedScene(tensor, np.asarray(pre.offset, dtype=np.float64),
                         [int(x) for x in np.bincount(pre.groups, minlength=4)], int(pts.shape[0]))


def generate_layout_text(
    model,
    tokenizer,
    point_cloud,
    detect_type: str = "all",
    categories: Sequence[str] = (),
    code_template: str = "",
    top_k: int = 10,
    top_p: float = 0.95,
    temperature: float = 0.6,
    num_beams: int = 1,
    seed: int = -1,
    max_new_tokens: int = 4096,
    do_sample: bool = True,
) -> str:
    """Prompt SpatialLM's way and generate for one scene; returns the decoded new text (special tokens dropped).

    Args:
        point_cloud: (1, M, C) rows of one scene.
        seed: >= 0 seeds ``transformers.set_seed`` before generating (as SpatialLM does per scene).
    """
    import torch
    from transformers import set_seed

    from .models.tokenizer import build_prompt

    if point_cloud.ndim != 3 or point_cloud.shape[0] != 1:
        raise ValueError(f"generate one scene per call: point_cloud must be (1, M, C), got {tuple(point_cloud.shape)}")
    if seed >= 0:
        set_seed(seed)
    host = _host(model)
    system = getattr(getattr(host, "config", None), "model_type", "") != "spatiallm_llama"
    text = build_prompt(tokenizer, detect_type, categories, code_template, system_prompt=system)
    enc = tokenizer(text, return_tensors="pt", add_special_tokens=False)
    device = next(host.parameters()).device
    kwargs: Dict[str, Any] = dict(
        input_ids=enc["input_ids"].to(device),
        attention_mask=enc["attention_mask"].to(device),
        point_clouds=point_cloud.to(device),
        max_new_tokens=int(max_new_tokens),
        do_sample=bool(do_sample),
        num_beams=int(num_beams),
        use_cache=True,
        pad_token_id=tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id,
    )
    if do_sample:
        kwargs.update(temperature=float(temperature), top_p=float(top_p), top_k=int(top_k))
    with torch.no_grad():
        out = model.generate(**kwargs)
    new = out[0, enc["input_ids"].shape[1]:]
    return tokenizer.decode(new, skip_special_tokens=True)


def prediction_to_layout(text: str, num_bins: int, offset: Sequence[float], source: Optional[str] = None):
    """Model text (bins, shifted frame) -> :class:`~spatiallm_rgbb.layout.Layout` in metres, input frame.

    Parses line by line like SpatialLM (skipped lines are kept in ``layout.warnings``), undiscretizes with
    ``num_bins``, then translates by ``offset`` (the positive shift's minimum corner).
    """
    from .layout import Layout

    layout = Layout.from_text(text, source=source, warn=False)
    layout.undiscretize(int(num_bins))
    layout.translate(np.asarray(offset, dtype=np.float64))
    return layout


def _short(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass
class SceneResult:
    """What :func:`predict_layout` did for one scene."""

    layout: Any
    text: str
    raw_text: str
    offset: np.ndarray
    group_counts: List[int]
    notes: List[str] = field(default_factory=list)


def predict_layout(
    model,
    tokenizer,
    points: np.ndarray,
    colors: Optional[np.ndarray] = None,
    groups: Optional[np.ndarray] = None,
    cleanup: bool = True,
    voxel_rule: str = "majority",
    precedence=None,
    intensity: float = 1.0,
    where: str = "point cloud",
    **generate_kwargs: Any,
) -> SceneResult:
    """One scene in memory -> its predicted layout in the input frame (see the module docstring for the steps).

    ``generate_kwargs`` go to :func:`generate_layout_text` (detect_type, categories, code_template, sampling...).
    """
    num_bins = num_bins_of(model)
    scene = prepare_point_cloud(points, colors, groups, num_bins, with_codes=is_wrapped_model(model), cleanup=cleanup,
                                voxel_rule=voxel_rule, precedence=precedence, intensity=intensity, where=where)
    raw = generate_layout_text(model, tokenizer, scene.point_cloud, **generate_kwargs)
    layout = prediction_to_layout(raw, num_bins, scene.offset, source=f"{where} (prediction)")
    notes = [_short(f"prediction line {w.line_number}: {w.reason}") for w in layout.warnings]
    return SceneResult(layout, layout.to_text(), raw, scene.offset, scene.group_counts, notes)


# ------------------------------------------------------------------------------------------------ command line
def _scene_files(point_cloud: str) -> Tuple[List[str], bool]:
    if os.path.isfile(point_cloud):
        return [point_cloud], False
    if os.path.isdir(point_cloud):
        files = sorted(glob.glob(os.path.join(point_cloud, "*.ply")))
        if not files:
            raise FileNotFoundError(f"{point_cloud}: the folder holds no .ply files")
        return files, True
    raise FileNotFoundError(f"point cloud file or folder not found: {point_cloud}")


def _output_path(output: str, cloud: str, folder_input: bool) -> str:
    if os.path.splitext(output)[-1]:
        if folder_input:
            raise ValueError(f"--output {output} looks like a file, but --point_cloud is a folder: give an output folder")
        return output
    return os.path.join(output, os.path.splitext(os.path.basename(cloud))[0] + ".txt")


def _source_for(args: argparse.Namespace, cloud: str, folder_input: bool) -> SemanticSource:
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
        stem = os.path.splitext(os.path.basename(cloud))[0]
        candidates = [os.path.join(path, stem + ext) for ext in _SOURCE_EXT[kind]]
        found = [c for c in candidates if os.path.isfile(c)]
        if not found:
            raise FileNotFoundError(f"--{kind}: no {' or '.join(candidates)} for {cloud}")
        path = found[0]
    return SemanticSource(kind, path, args.label_map, None, args.target_group)


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``infer`` options to a parser."""
    p.add_argument("-p", "--point_cloud", required=True, help="a point cloud file or a folder of .ply files")
    p.add_argument("-o", "--output", required=True, help="output layout .txt file, or a folder for several")
    p.add_argument("-m", "--model_path", required=True, help="local folder of the model (save_pretrained output)")
    p.add_argument("--adapter", help="save_adapter folder or LoRA bundle to apply (required by a semantic source)")
    p.add_argument("-d", "--detect_type", default="all", choices=["all", "arch", "object"],
                   help="all: wall, door, window, box; arch: wall, door, window; object: box")
    p.add_argument("-c", "--category", nargs="+", default=[], help="box categories to detect (default: all)")
    p.add_argument("-t", "--code_template_file", default=None,
                   help="the prompt's reference code (default: <model_path>/code_template.txt if present)")
    p.add_argument("--top_k", type=int, default=10, help="top-k filtering")
    p.add_argument("--top_p", type=float, default=0.95, help="nucleus filtering")
    p.add_argument("--temperature", type=float, default=0.6, help="sampling temperature")
    p.add_argument("--num_beams", type=int, default=1, help="beam search width")
    p.add_argument("--greedy", action="store_true", help="greedy decoding instead of sampling")
    p.add_argument("--seed", type=int, default=-1, help="seed per scene; negative: no seeding")
    p.add_argument("--max_new_tokens", type=int, default=4096, help="most tokens generated per scene")
    p.add_argument("--inference_dtype", default="auto", help="float32, bfloat16, float16 or auto")
    p.add_argument("--device", default="auto", help="cpu, cuda[:i] or auto")
    p.add_argument("--no_cleanup", action="store_true", help="skip SpatialLM's cleanup of the cloud")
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


def _code_template(args: argparse.Namespace) -> str:
    path = args.code_template_file
    if path is None:
        default = os.path.join(args.model_path, "code_template.txt")
        if not os.path.isfile(default):
            print("warning: no --code_template_file and no code_template.txt in the model folder: the prompt carries "
                  "no reference code (SpatialLM models expect their code_template.txt)", file=sys.stderr)
            return ""
        path = default
    if not os.path.isfile(path):
        raise FileNotFoundError(f"code template file not found: {path}")
    with open(path, "r", encoding="utf-8") as f:
        return f.read()


def run(args: argparse.Namespace) -> int:
    """Run ``infer`` from parsed arguments; returns 0, or 2 on bad input (message on stderr)."""
    from tqdm import tqdm

    from .data.groups import parse_precedence
    from .data.ply import read_point_cloud
    from .data.preprocess import grid_size_for
    from .layout.categories import CATEGORY_SETS

    try:
        files, folder_input = _scene_files(args.point_cloud)
        outputs = [_output_path(args.output, f, folder_input) for f in files]
        sources = [_source_for(args, f, folder_input) for f in files]
        if not 0.0 < args.intensity <= 1.0:
            raise ValueError(f"--intensity must be in (0, 1], got {args.intensity}")
        if args.label_map and not any(s.kind in ("labels", "label_property") for s in sources):
            raise ValueError("--label_map applies to --labels or --label_property only")
        precedence = parse_precedence(args.precedence)
        known = set().union(*CATEGORY_SETS.values())
        unknown = [c for c in args.category if c not in known]
        if unknown:
            print(f"warning: categories {unknown} are in none of the known category sets", file=sys.stderr)
        code_template = _code_template(args)
        model, tokenizer = load_model(args.model_path, args.adapter, args.inference_dtype, args.device)
        if not is_wrapped_model(model) and any(s.kind for s in sources):
            raise ValueError("a semantic source needs --adapter: the model has no RGBB adapter to read the code")
        num_bins = num_bins_of(model)
        voxel = grid_size_for(num_bins)
        for cloud_file, out_file, source in tqdm(list(zip(files, outputs, sources)), desc="infer", file=sys.stderr):
            cloud = read_point_cloud(
                cloud_file,
                label_property=source.label_property if source.kind == "label_property" else None,
                labels_path=source.path if source.kind == "labels" else None,
            )
            groups, notes = scene_groups(cloud, source, voxel, precedence)
            result = predict_layout(
                model, tokenizer, cloud.points, cloud.colors, groups,
                cleanup=not args.no_cleanup, voxel_rule=args.voxel_rule, precedence=precedence,
                intensity=args.intensity, where=cloud_file,
                detect_type=args.detect_type, categories=args.category, code_template=code_template,
                top_k=args.top_k, top_p=args.top_p, temperature=args.temperature, num_beams=args.num_beams,
                seed=args.seed, max_new_tokens=args.max_new_tokens, do_sample=not args.greedy,
            )
            os.makedirs(os.path.dirname(os.path.abspath(out_file)), exist_ok=True)
            with open(out_file, "w", encoding="utf-8") as f:
                f.write(result.text)
            for note in notes + result.notes:
                print(f"warning: {cloud_file}: {note}", file=sys.stderr)
            counts = result.group_counts
            tqdm.write(
                f"{cloud_file} -> {out_file}: {len(result.layout.entities())} entities "
                f"(input voxels: furniture {counts[1]}, wall {counts[2]}, opening {counts[3]}, other {counts[0]})",
                file=sys.stderr,
            )
    except (ValueError, FileNotFoundError, OSError) as exc:
        print(f"spatiallm-rgbb infer: error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Standalone entry: ``python -m spatiallm_rgbb.infer ...``."""
    parser = add_arguments(argparse.ArgumentParser(prog="spatiallm-rgbb infer", description=__doc__,
                                                   formatter_class=argparse.RawDescriptionHelpFormatter))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
