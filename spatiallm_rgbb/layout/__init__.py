"""SpatialLM layout language: entities, the Layout container, text parse/serialize, discretization,
category lists."""

from .categories import ARKITSCENES_17, CATEGORY_SETS, LAYOUT_CLASSES, SPATIALLM_59, SPATIALLM_EVAL_20
from .entities import (
    NORMALIZATION_PRESET,
    WORLD_SIZE,
    Bbox,
    Door,
    ParseWarning,
    Wall,
    Window,
    box_corners,
    discretize_value,
    grid_size,
    undiscretize_value,
)
from .scene import Layout, layout_to_text, parse_layout
from .text import LayoutParseError, LayoutParseWarning, parse_entities

__all__ = [
    "ARKITSCENES_17", "CATEGORY_SETS", "LAYOUT_CLASSES", "SPATIALLM_59", "SPATIALLM_EVAL_20",
    "NORMALIZATION_PRESET", "WORLD_SIZE", "Bbox", "Door", "Layout", "ParseWarning", "Wall", "Window",
    "box_corners", "discretize_value", "grid_size", "undiscretize_value",
    "LayoutParseError", "LayoutParseWarning", "layout_to_text", "parse_entities", "parse_layout",
]
