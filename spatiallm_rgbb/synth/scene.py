"""``generate_scene``: one seeded synthetic indoor scene with its ground-truth layout.

Same seed and config -> a bit-identical scene. The seed's generator
(``numpy.random.default_rng(seed)``) is split into three independent streams (floor plan, furniture,
sampling), so changing a sampling knob (density, noise, dropouts) keeps the layout unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..layout import Bbox, Door, Layout, Wall, Window
from .config import SceneConfig
from .floorplan import FloorPlan, make_floorplan
from .furniture import BoxGeom, place_furniture, touching_pairs
from .sampling import sample_scene


@dataclass
class Scene:
    """A synthetic scene.

    Attributes:
        seed: the seed it was generated from.
        points: (N, 3) float32 xyz in metres (z up, floor at z = 0; all coordinates > 0 unless
            ``SceneConfig.room_offset`` adds outside ground below the room's low x / y).
        colors: (N, 3) uint8 RGB.
        groups: (N,) int64 group ids (0 other, 1 furniture, 2 wall, 3 opening; ``spatiallm_rgbb.codes``).
        instances: (N,) int64 instance ids, -1 for none (floor, ceiling). Instance ids follow the layout
            order: wall ``i`` -> ``i``; door ``j`` -> ``n_walls + j``; window ``j`` -> ``n_walls +
            n_doors + j``; box ``k`` -> ``n_walls + n_doors + n_windows + k`` (see :func:`instance_table`).
        layout: the ground truth as a :class:`spatiallm_rgbb.layout.Layout` (metres, radians).
        stats: per-scene numbers (rooms, L-shape, density factor, minimum opening width, counts ...).
    """

    seed: int
    points: np.ndarray
    colors: np.ndarray
    groups: np.ndarray
    instances: np.ndarray
    layout: Layout
    stats: dict = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return int(len(self.points))

    def layout_text(self) -> str:
        """The ground truth in SpatialLM's layout language."""
        return self.layout.to_text()


def instance_table(layout: Layout) -> list[tuple[str, object]]:
    """Instance id -> (kind, entity): walls, doors, windows, boxes in layout order (ids 0, 1, ...)."""
    return ([("wall", w) for w in layout.walls] + [("door", d) for d in layout.doors]
            + [("window", w) for w in layout.windows] + [("bbox", b) for b in layout.bboxes])


def _g(x) -> float:
    """A value already on the 1 cm / 0.01 rad grid, as its shortest float (drops float fuzz only)."""
    return float(round(float(x), 2))


def plan_to_layout(plan: FloorPlan, boxes: list[BoxGeom]) -> Layout:
    """The floor plan and boxes as SpatialLM layout entities (metres, 1 cm grid, radians)."""
    layout = Layout()
    for i, w in enumerate(plan.walls):
        layout.walls.append(Wall(i, _g(w.a[0]), _g(w.a[1]), 0.0, _g(w.b[0]), _g(w.b[1]), 0.0, _g(w.height), _g(w.thickness)))
    for o in plan.openings:
        c = o.center(plan.walls)
        cls, dest = (Door, layout.doors) if o.kind == "door" else (Window, layout.windows)
        dest.append(cls(len(dest), o.wall, _g(c[0]), _g(c[1]), _g(c[2]), _g(o.width), _g(o.height)))
    for k, b in enumerate(boxes):
        layout.bboxes.append(Bbox(k, b.class_name, _g(b.center[0]), _g(b.center[1]), _g(b.center[2]), _g(b.angle),
                                  _g(b.size[0]), _g(b.size[1]), _g(b.size[2])))
    return layout


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r} ({type(seed).__name__})")
    return int(seed)


def generate_scene(seed: int, config: Optional[SceneConfig] = None) -> Scene:
    """Generate one scene from ``seed`` (non-negative int) with ``config`` (default: ``SceneConfig()``).

    Returns a :class:`Scene` whose per-point groups/instances agree with its layout: furniture points
    lie in their box, opening points in their door/window rectangle (within the wall's thickness),
    wall points in their wall and outside its holes (up to the xyz noise).
    """
    seed = _check_seed(seed)
    cfg = SceneConfig() if config is None else config
    if not isinstance(cfg, SceneConfig):
        raise TypeError(f"config must be a SceneConfig or None, got {type(cfg).__name__}")
    rng = np.random.default_rng(seed)
    plan_rng, furn_rng, samp_rng = rng.spawn(3)
    plan = make_floorplan(plan_rng, cfg)
    boxes = place_furniture(plan, furn_rng, cfg)
    cloud = sample_scene(plan, boxes, samp_rng, cfg)
    layout = plan_to_layout(plan, boxes)
    widths = [o.width for o in plan.openings]
    door_w = [o.width for o in plan.openings if o.kind == "door"]
    win_w = [o.width for o in plan.openings if o.kind == "window"]
    stats = {
        "num_points": int(len(cloud.points)),
        "num_rooms": len(plan.rooms),
        "l_shaped": bool(plan.l_shaped),
        "num_walls": len(layout.walls),
        "num_doors": len(layout.doors),
        "num_windows": len(layout.windows),
        "num_furniture": len(layout.bboxes),
        "num_touching_pairs": touching_pairs(boxes),
        "min_opening_width": float(min(widths)) if widths else math.nan,
        "min_door_width": float(min(door_w)) if door_w else math.nan,
        "min_window_width": float(min(win_w)) if win_w else math.nan,
        "density_factor": float(cloud.density_factor),
        "low_support": bool(cloud.density_factor < 1.0),
        "wall_height": float(plan.height),
        "floor_area": float(sum(f.area for f in plan.free)),
    }
    return Scene(seed, cloud.points, cloud.colors, cloud.groups, cloud.instances, layout, stats)
