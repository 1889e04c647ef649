"""One scene through the host: SpatialLM's cleanup and preprocessing carrying the groups, prompt, generate, decode.

Per scene, as SpatialLM's ``inference.py`` does: clean the cloud up (voxel downsample at the grid size + statistical
outlier removal), preprocess (positive shift, colours to [-1, 1], grid sampling at 32 m / num_bins), prompt,
``generate`` (one scene per call: SpatialLM's host decodes a batch of scenes with different point-token counts
wrongly after the first token), parse, undiscretize and translate back to the input frame
(:func:`spatiallm_rgbb.layout.decode.decode_layout`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
from transformers import set_seed

from ..data.ply import cleanup as cleanup_cloud
from ..data.preprocess import grid_size_for, preprocess_point_cloud
from ..layout.decode import decode_layout
from ..models.tokenizer import build_prompt
from .loading import find_host, is_wrapped_model, num_bins_of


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
    if groups is not None and not with_codes:
        raise ValueError("a semantic source was given, but the model has no RGBB adapter to read it (pass --adapter)")
    pts, col, grp = np.asarray(points, dtype=np.float64), colors, groups
    if cleanup:
        res = cleanup_cloud(pts, grid_size_for(num_bins), colors=col, groups=grp, precedence=precedence, where=where)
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
    if point_cloud.ndim != 3 or point_cloud.shape[0] != 1:
        raise ValueError(f"generate one scene per call: point_cloud must be (1, M, C), got {tuple(point_cloud.shape)}")
    if seed >= 0:
        set_seed(seed)
    host = find_host(model)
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
    layout = decode_layout(raw, num_bins, scene.offset, source=f"{where} (prediction)").layout
    notes = [_short(f"prediction line {w.line_number}: {w.reason}") for w in layout.warnings]
    return SceneResult(layout, layout.to_text(), raw, scene.offset, scene.group_counts, notes)


__all__ = ["PreparedScene", "SceneResult", "generate_layout_text", "predict_layout", "prepare_point_cloud"]
