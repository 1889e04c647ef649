"""``SceneConfig``: every knob of the procedural scene generator (metres, radians, points per m^2).

Two presets: :meth:`SceneConfig.default` (a typical scene has about 20k-60k points) and
:meth:`SceneConfig.tiny` (one small room, about 3k-5k points, for tests).
"""

from __future__ import annotations

import math

import dataclasses
from dataclasses import dataclass
from typing import Any, Tuple

Range = Tuple[float, float]


def _check_range(name: str, value: Any, lo: float | None = None, hi: float | None = None) -> None:
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise ValueError(f"SceneConfig.{name}: expected a (low, high) pair, got {value!r}")
    a, b = float(value[0]), float(value[1])
    if not a <= b:
        raise ValueError(f"SceneConfig.{name}: expected low <= high, got {value!r}")
    if lo is not None and a < lo:
        raise ValueError(f"SceneConfig.{name}: expected values >= {lo}, got {value!r}")
    if hi is not None and b > hi:
        raise ValueError(f"SceneConfig.{name}: expected values <= {hi}, got {value!r}")


def _check_prob(name: str, value: Any) -> None:
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"SceneConfig.{name}: expected a probability in [0, 1], got {value!r}")


@dataclass(frozen=True)
class SceneConfig:
    """Knobs of :func:`spatiallm_rgbb.synth.generate_scene`.

    Floor plan:
        footprint_size: side lengths (m) of the footprint's bounding rectangle, per axis.
        room_scale_per_extra_room: the split axis of a multi-room footprint is stretched by this
            factor per extra room ...
        max_footprint_side: ... up to this length (m).
        l_shape_prob: probability that the footprint is L-shaped (a rectangle minus a corner notch).
        multi_room_probs: probabilities of 1, 2, 3 rooms (an interior wall splits the footprint).
        min_room_width: smallest room extent (m) across a split.
        wall_height: wall height range (m), one value per scene.
        exterior_thickness / interior_thickness: wall thickness ranges (m).
        outer_face_prob: per-scene probability that the outer faces of exterior walls are sampled
            (otherwise only the faces seen from inside).
        ceiling_prob: per-scene probability of a sampled ceiling (then wall tops are hidden).

    Openings (all on walls, flush with them):
        door_width, door_height, window_width, window_height, window_sill: ranges (m).
        windows_per_room: (min, max) count of windows tried per room on its exterior walls.
        interior_door_prob: probability that an interior wall gets a door.
        entrance_door_prob: probability of a door on an exterior wall (at least one door or window
            is always placed when a wall has room for it).
        door_leaf_prob: probability that a door has a closed leaf (else an empty doorway).
        door_recess: how far (m) the leaf sits inside the hole behind the wall face.
        window_pane_density: density factor of the sparse window pane relative to other surfaces.
        invisible_openings: doors and windows geometrically invisible: no reveals, leaf, pane or threshold; the
            opening is sampled flush with each sampled face of its wall, with that face's surface (colour and
            density), so only the labels (the code) tell it from the wall.

    Furniture:
        groups_per_room: (min, max) arrangements tried per room.
        clutter_prob: probability that an arrangement is packed (touching instances).
        free_yaw_prob: probability that a free-standing arrangement gets an arbitrary yaw.
        yaw_jitter: std (rad) of a small yaw perturbation of wall-aligned arrangements.
        placement_tries: random placements tried per arrangement before it is dropped.

    Sampling:
        points_per_m2: surface density of every sampled face (before all factors).
        surface_density_jitter: log-normal sigma of a per-surface density factor.
        low_support_prob: per-scene probability of a low-support scene ...
        low_support_factor: ... whose density is multiplied by a factor from this range.
        noise_std: Gaussian xyz noise (m) on every point.
        small_holes: (min, max) count of small holes per 10 m^2 of floor.
        small_hole_radius: radius range (m) of small holes.
        occluders: (min, max) count of large occlusion-like dropout blobs per scene.
        occluder_radius: radius range (m) of those blobs.
        occluder_keep: fraction of points kept inside an occluder blob.
        colour_noise_std: per-point Gaussian colour noise (0-255 units).
        max_points: if set, a uniform random subset of at most this many points is kept.
        room_offset: (min, max) width (m) of a sparse outside ground strip (group other) on the low x and low y
            sides of the scene, drawn per side; (0, 0): none. After SpatialLM's positive shift the room then
            starts at a random offset instead of always at the origin, so a prior cannot place its walls.
        outside_ground_density: density factor of that strip relative to other surfaces.
    """

    footprint_size: Range = (3.5, 7.0)
    room_scale_per_extra_room: float = 0.45
    max_footprint_side: float = 11.0
    l_shape_prob: float = 0.35
    multi_room_probs: Tuple[float, float, float] = (0.55, 0.33, 0.12)
    min_room_width: float = 2.0
    wall_height: Range = (2.5, 3.1)
    exterior_thickness: Range = (0.14, 0.30)
    interior_thickness: Range = (0.08, 0.16)
    outer_face_prob: float = 0.3
    ceiling_prob: float = 0.25

    door_width: Range = (0.62, 1.2)
    door_height: Range = (1.9, 2.2)
    window_width: Range = (0.4, 2.0)
    window_height: Range = (0.5, 1.5)
    window_sill: Range = (0.3, 1.2)
    windows_per_room: Tuple[int, int] = (0, 3)
    interior_door_prob: float = 0.9
    entrance_door_prob: float = 0.8
    door_leaf_prob: float = 0.85
    door_recess: Range = (0.02, 0.06)
    window_pane_density: float = 0.3
    invisible_openings: bool = False

    groups_per_room: Tuple[int, int] = (2, 5)
    clutter_prob: float = 0.5
    free_yaw_prob: float = 0.3
    yaw_jitter: float = 0.04
    placement_tries: int = 40

    points_per_m2: float = 300.0
    surface_density_jitter: float = 0.25
    low_support_prob: float = 0.15
    low_support_factor: Range = (0.15, 0.4)
    noise_std: float = 0.008
    small_holes: Tuple[int, int] = (2, 8)
    small_hole_radius: Range = (0.05, 0.18)
    occluders: Tuple[int, int] = (1, 4)
    occluder_radius: Range = (0.25, 0.7)
    occluder_keep: float = 0.1
    colour_noise_std: float = 6.0
    max_points: int | None = None
    room_offset: Range = (0.0, 0.0)
    outside_ground_density: float = 0.15

    def __post_init__(self) -> None:
        for name in ("footprint_size", "wall_height", "exterior_thickness", "interior_thickness",
                     "door_width", "door_height", "window_width", "window_height", "window_sill",
                     "door_recess", "small_hole_radius", "occluder_radius", "room_offset"):
            _check_range(name, getattr(self, name), lo=0.0)
        for name in ("windows_per_room", "groups_per_room", "small_holes", "occluders"):
            _check_range(name, getattr(self, name), lo=0)
        _check_range("low_support_factor", self.low_support_factor, lo=0.0, hi=1.0)
        for name in ("l_shape_prob", "outer_face_prob", "ceiling_prob", "interior_door_prob",
                     "entrance_door_prob", "door_leaf_prob", "clutter_prob", "free_yaw_prob",
                     "low_support_prob", "occluder_keep"):
            _check_prob(name, getattr(self, name))
        probs = tuple(float(p) for p in self.multi_room_probs)
        if len(probs) != 3 or min(probs) < 0 or abs(sum(probs) - 1.0) > 1e-6:
            raise ValueError(
                f"SceneConfig.multi_room_probs: expected 3 probabilities (1, 2, 3 rooms) summing to 1, "
                f"got {self.multi_room_probs!r}"
            )
        if self.footprint_size[0] < 1.5:
            raise ValueError(
                f"SceneConfig.footprint_size: expected sides >= 1.5 m, got {self.footprint_size!r}"
            )
        if self.wall_height[0] <= self.door_height[1] + 0.1:
            raise ValueError(
                f"SceneConfig.wall_height {self.wall_height} must start above door_height's maximum "
                f"{self.door_height[1]} + 0.1 m"
            )
        if self.window_sill[1] + self.window_height[0] > self.wall_height[0] - 0.1:
            raise ValueError(
                f"SceneConfig: window_sill max {self.window_sill[1]} + window_height min {self.window_height[0]} "
                f"must fit below wall_height min {self.wall_height[0]} - 0.1 m"
            )
        for name in ("points_per_m2",):
            value = float(getattr(self, name))
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"SceneConfig.{name}: expected a finite positive number, got {getattr(self, name)!r}")
        for name in ("noise_std", "surface_density_jitter", "colour_noise_std", "yaw_jitter", "window_pane_density",
                     "outside_ground_density"):
            value = float(getattr(self, name))
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"SceneConfig.{name}: expected a finite number >= 0, got {getattr(self, name)!r}")
        if int(self.placement_tries) < 1:
            raise ValueError(f"SceneConfig.placement_tries: expected >= 1, got {self.placement_tries!r}")
        if self.max_points is not None and int(self.max_points) < 1:
            raise ValueError(f"SceneConfig.max_points: expected None or >= 1, got {self.max_points!r}")
        if self.min_room_width <= 0:
            raise ValueError(f"SceneConfig.min_room_width: expected > 0, got {self.min_room_width!r}")

    # -- presets ---------------------------------------------------------------------------------
    @classmethod
    def default(cls) -> "SceneConfig":
        """The default scene: 1-3 rooms, a typical scene has about 20k-60k points."""
        return cls()

    @classmethod
    def tiny(cls) -> "SceneConfig":
        """A small single-room scene (sometimes L-shaped) of about 3k-5k points, for tests."""
        return cls(
            footprint_size=(3.2, 4.6),
            multi_room_probs=(1.0, 0.0, 0.0),
            l_shape_prob=0.35,
            min_room_width=1.6,
            groups_per_room=(2, 3),
            windows_per_room=(1, 2),
            points_per_m2=55.0,
            small_holes=(1, 3),
            occluders=(0, 2),
            placement_tries=25,
        )

    @classmethod
    def reading(cls) -> "SceneConfig":
        """The ``tiny`` room made to need reading: wide room sizes (sides 2.5-7.5 m) at a random offset after the
        positive shift (0-2.5 m of sparse outside ground), so no prior can place the walls; one furniture
        arrangement at most."""
        return cls.tiny().replace(footprint_size=(2.5, 7.5), room_offset=(0.0, 2.5), groups_per_room=(0, 1))

    def replace(self, **changes: Any) -> "SceneConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-dict form (JSON-serializable)."""
        return dataclasses.asdict(self)
