"""Seeded procedural indoor scenes with SpatialLM-language ground truth (the synthetic benchmark's data).

``generate_scene(seed, config)`` -> :class:`Scene` (points, colours, per-point groups and instances,
layout); ``write_dataset(out_dir, n_scenes, seed, config)`` writes PLY + layout txt + labels + a fixed
split. ``label_violations`` checks labels against a layout. Nothing here imports open3d at import time.
"""

from .checks import label_violations
from .config import SceneConfig
from .dataset import (
    METADATA_COLUMNS,
    assign_splits,
    read_ply,
    read_scene,
    scene_id,
    scene_seeds,
    write_dataset,
    write_ply,
)
from .furniture import FURNITURE_CLASSES
from .scene import Scene, generate_scene, instance_table

__all__ = [
    "FURNITURE_CLASSES", "METADATA_COLUMNS", "Scene", "SceneConfig", "assign_splits", "generate_scene",
    "instance_table", "label_violations", "read_ply", "read_scene", "scene_id", "scene_seeds",
    "write_dataset", "write_ply",
]
