"""Semantic sources and the input pipeline: from what users have to the host's ``point_clouds`` rows.

Modules (one job each):

* :mod:`.groups`: class names / ids / instance ids -> the four groups; precedence specs;
* :mod:`.oracle`: oracle groups from a metric SpatialLM layout;
* :mod:`.lift`: groups lifted from 2D masks through aligned point maps, views fused on a voxel grid;
* :mod:`.target`: click / target-only inputs;
* :mod:`.controls`: the paper's controls (random code, perturbation, intensity, support switches);
* :mod:`.voxel`: the per-voxel group rule shared by fusion, cleanup and grid sampling;
* :mod:`.preprocess`: SpatialLM-compatible preprocessing carrying the code through voxelization;
* :mod:`.ply`: PLY read / write with open3d and SpatialLM's cleanup keeping labels;
* :mod:`.preview`: PNG preview (top + oblique view);
* :mod:`.colorize`: the ``spatiallm-rgbb colorize`` command;
* :mod:`.dataset`: a torch Dataset of SpatialLM-style SFT samples and the NaN-padding collator;
* :mod:`.tiny_scene`: a tiny synthetic room for examples and tests.

Nothing here imports open3d or matplotlib at import time.
"""

from typing import TYPE_CHECKING

from ..lazy_exports import lazy_exports

_EXPORTS = {
    **{n: '.dataset' for n in ('LayoutDataset', 'PointCloudCollator', 'SceneRecord', 'records_from_folder', 'training_layout_text')},
    **{n: '.controls' for n in ('perturb_groups', 'random_code', 'scale_intensity', 'switch_groups', 'switch_instances')},
    **{n: '.groups' for n in ('DEFAULT_PRECEDENCE', 'build_label_map', 'default_label_map', 'ids_to_groups', 'labels_to_groups', 'load_label_map', 'names_to_groups', 'normalize_class_name', 'parse_precedence')},
    **{n: '.lift' for n in ('LiftResult', 'View', 'lift_views')},
    **{n: '.oracle' for n in ('OracleResult', 'oracle_from_text', 'oracle_groups', 'oracle_labels')},
    **{n: '.preprocess' for n in ('DEFAULT_NUM_BINS', 'Preprocessed', 'grid_size_for', 'preprocess_point_cloud')},
    **{n: '.target' for n in ('target_groups_from_indices', 'target_groups_from_pixel_index', 'target_groups_from_point_map')},
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from .dataset import LayoutDataset, PointCloudCollator, SceneRecord, records_from_folder, training_layout_text
    from .controls import perturb_groups, random_code, scale_intensity, switch_groups, switch_instances
    from .groups import (
        DEFAULT_PRECEDENCE,
        build_label_map,
        default_label_map,
        ids_to_groups,
        labels_to_groups,
        load_label_map,
        names_to_groups,
        normalize_class_name,
        parse_precedence,
    )
    from .lift import LiftResult, View, lift_views
    from .oracle import OracleResult, oracle_from_text, oracle_groups, oracle_labels
    from .preprocess import DEFAULT_NUM_BINS, Preprocessed, grid_size_for, preprocess_point_cloud
    from .target import target_groups_from_indices, target_groups_from_pixel_index, target_groups_from_point_map

__all__ = [
    "LayoutDataset", "PointCloudCollator", "SceneRecord", "records_from_folder", "training_layout_text",
    "perturb_groups", "random_code", "scale_intensity", "switch_groups", "switch_instances",
    "DEFAULT_PRECEDENCE", "build_label_map", "default_label_map", "ids_to_groups", "labels_to_groups",
    "load_label_map", "names_to_groups", "normalize_class_name", "parse_precedence",
    "LiftResult", "View", "lift_views",
    "OracleResult", "oracle_from_text", "oracle_groups", "oracle_labels",
    "DEFAULT_NUM_BINS", "Preprocessed", "grid_size_for", "preprocess_point_cloud",
    "target_groups_from_indices", "target_groups_from_pixel_index", "target_groups_from_point_map",
]
