"""Benchmark inputs: a synthetic scene voxelized like SpatialLM, subsampled to N rows, with prompt and answer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict

import numpy as np
import torch

from spatiallm_rgbb.codes import GROUP_NAMES
from spatiallm_rgbb.data.dataset import training_layout_text
from spatiallm_rgbb.data.preprocess import preprocess_point_cloud
from spatiallm_rgbb.models.tokenizer import build_prompt
from spatiallm_rgbb.synth import SceneConfig, generate_scene

from .constants import DEFAULT_SCENE_SEED, NUM_BINS


@dataclass
class BenchInput:
    """One benchmark input: a synthetic scene voxelized like SpatialLM and subsampled to ``n_points`` rows.

    Attributes:
        n_points: N rows.
        rows: (N, 12) float32 ``[grid(3), xyz(3) m, rgb(3), code(3)]`` (the host's rows + the RGBB code).
        foreground_fraction: f, the fraction of rows with a non-black code.
        group_counts: rows per group (other, furniture, wall, opening).
        prompt_ids: (P,) long SpatialLM prompt with the point span.
        answer_ids: (A,) long layout text of the scene + end token (training target).
        scene_seed, points_per_m2: how the scene was generated.
        voxels: voxels of the preprocessed scene before subsampling.
    """

    n_points: int
    rows: torch.Tensor
    foreground_fraction: float
    group_counts: Dict[str, int]
    prompt_ids: torch.Tensor
    answer_ids: torch.Tensor
    scene_seed: int
    points_per_m2: float
    voxels: int

    def describe(self) -> Dict[str, Any]:
        return {
            "n_points": self.n_points,
            "foreground_fraction": round(self.foreground_fraction, 4),
            "floor_1_plus_f": round(1.0 + self.foreground_fraction, 4),
            "group_counts": self.group_counts,
            "scene_seed": self.scene_seed,
            "points_per_m2": round(self.points_per_m2, 1),
            "voxels_before_subsampling": self.voxels,
            "prompt_tokens": int(self.prompt_ids.numel()),
            "answer_tokens": int(self.answer_ids.numel()),
        }


def make_input(n_points: int, tokenizer, scene_seed: int = DEFAULT_SCENE_SEED, sample_seed: int = 0) -> BenchInput:
    """Generate the synth scene ``scene_seed`` dense enough for ``n_points`` voxels, preprocess it, subsample.

    The density is raised until the 2.5 cm voxelization holds at least ``n_points`` voxels; then ``n_points`` rows
    are drawn uniformly without replacement (seeded) and kept in the host's row order.

    Raises:
        ValueError: ``n_points`` < 64, or the scene cannot reach ``n_points`` voxels.
    """
    n_points = int(n_points)
    if n_points < 64:
        raise ValueError(f"n_points must be >= 64 (the encoders need a few voxels per group), got {n_points}")
    ppm = max(20.0, 300.0 * n_points / 50_000 * 1.2)
    for _ in range(8):
        scene = generate_scene(scene_seed, SceneConfig().replace(points_per_m2=ppm))
        pre = preprocess_point_cloud(scene.points, scene.colors, groups=scene.groups, num_bins=NUM_BINS)
        if pre.point_cloud.shape[0] >= n_points:
            break
        ppm *= 1.5
    else:
        raise ValueError(
            f"scene {scene_seed} reaches only {pre.point_cloud.shape[0]} voxels at {ppm:.0f} points/m^2; "
            f"asked for {n_points} points: pick a larger scene (--scene-seed) or fewer points"
        )
    rng = np.random.default_rng(sample_seed)
    keep = np.sort(rng.choice(pre.point_cloud.shape[0], n_points, replace=False))
    rows = torch.as_tensor(np.ascontiguousarray(pre.point_cloud[keep]), dtype=torch.float32)
    groups = pre.groups[keep]
    counts = np.bincount(groups, minlength=4)
    prompt = tokenizer(build_prompt(tokenizer), add_special_tokens=False)["input_ids"]
    answer = tokenizer(training_layout_text(scene.layout, pre.offset, NUM_BINS), add_special_tokens=False)["input_ids"]
    answer += tokenizer(tokenizer.eos_token, add_special_tokens=False)["input_ids"]
    return BenchInput(
        n_points=n_points,
        rows=rows,
        foreground_fraction=float((groups > 0).mean()),
        group_counts={name: int(c) for name, c in zip(GROUP_NAMES, counts)},
        prompt_ids=torch.tensor(prompt, dtype=torch.long),
        answer_ids=torch.tensor(answer, dtype=torch.long),
        scene_seed=int(scene_seed),
        points_per_m2=float(ppm),
        voxels=int(pre.point_cloud.shape[0]),
    )
