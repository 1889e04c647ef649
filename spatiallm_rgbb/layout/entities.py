"""SpatialLM layout entities (walls, doors, windows, boxes) and the discretization that maps metric
values to the model's integer bins (the container is :class:`~spatiallm_rgbb.layout.scene.Layout`).

Units: metres for positions/sizes, radians for ``Bbox.angle_z``; z is up. Values keep the number type
they were given (``int`` for discretized bins, ``float`` for metric values) so that text written by
SpatialLM round-trips exactly through :meth:`Layout.from_text` / :meth:`Layout.to_text`.

Discretization follows SpatialLM (``spatiallm/layout/entity.py``): a value ``v`` of a field with
range ``(lo, hi)`` becomes ``clip(int((v - lo) / (hi - lo) * num_bins), 0, num_bins - 1)`` (``int``
truncates toward zero, no half-bin offset) and a bin ``k`` becomes ``k / num_bins * (hi - lo) + lo``.
Ranges: world positions (0, 32) m, wall height/thickness and opening height (0, 25.6) m, opening width
(0, 25.6) m, box scale (0, 20) m, box angle (-6.2832, 6.2832) rad. SpatialLM's point grid size is
``32 / num_bins`` m (num_bins = 1280 gives 0.025 m). Predictions come out in the frame of the
positively shifted input cloud; :meth:`Layout.translate` by the cloud's minimum corner moves them back.

Validation (every constructor): each number must be finite (``ValueError`` naming the field for NaN/inf)
and a bool or non-numeric text is refused (``TypeError`` / ``ValueError``); sizes (wall ``height`` and
``thickness``, opening ``width`` and ``height``, box ``scale_x/y/z``) must be >= 0 (``ValueError``). The
text parser turns these errors into skipped, reported lines (or raises them with ``strict=True``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields
from typing import ClassVar, NamedTuple, Optional, Sequence, Union

import numpy as np

Number = Union[int, float]

NORMALIZATION_PRESET: dict[str, tuple[float, float]] = {
    "world": (0.0, 32.0),
    "height": (0.0, 25.6),
    "width": (0.0, 25.6),
    "scale": (0.0, 20.0),
    "angle": (-6.2832, 6.2832),
}
WORLD_SIZE: float = NORMALIZATION_PRESET["world"][1] - NORMALIZATION_PRESET["world"][0]


def grid_size(num_bins: int) -> float:
    """Edge length in metres of one bin of the 32 m world: ``32 / num_bins``."""
    _check_num_bins(num_bins)
    return WORLD_SIZE / num_bins


def _check_num_bins(num_bins: int) -> None:
    if isinstance(num_bins, bool) or not isinstance(num_bins, (int, np.integer)) or num_bins < 1:
        raise ValueError(f"num_bins must be a positive integer, got {num_bins!r}")


def discretize_value(value: Number, preset: str, num_bins: int) -> int:
    """Metric ``value`` -> integer bin in ``[0, num_bins - 1]`` exactly as SpatialLM computes it.

    ``preset`` is a key of :data:`NORMALIZATION_PRESET`. Raises ``ValueError`` for NaN/inf values.
    """
    _check_num_bins(num_bins)
    lo, hi = NORMALIZATION_PRESET[preset]
    scaled = (value - lo) / (hi - lo) * num_bins
    if not math.isfinite(scaled):
        raise ValueError(f"cannot discretize non-finite value {value!r} (preset {preset!r})")
    return int(min(max(int(scaled), 0), num_bins - 1))


def undiscretize_value(bin_value: Number, preset: str, num_bins: int) -> float:
    """Integer bin -> metric value (``bin / num_bins * (hi - lo) + lo``), as SpatialLM computes it."""
    _check_num_bins(num_bins)
    lo, hi = NORMALIZATION_PRESET[preset]
    return float(bin_value / num_bins * (hi - lo) + lo)


def _number(value: object, name: str) -> Number:
    """Coerce to ``int`` (kept for integer input) or a finite ``float``.

    Raises ``TypeError`` for bools and non-numbers, ``ValueError`` naming ``name`` for text that is
    not a number and for NaN/inf."""
    if isinstance(value, bool):
        raise TypeError(f"{name}: expected a number, got bool {value!r}")
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, str):
        text = value.strip()
        try:
            return int(text)
        except ValueError:
            pass
        try:
            number = float(text)
        except ValueError:
            raise ValueError(f"{name}: {value!r} is not a number") from None
    else:
        try:
            number = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise TypeError(f"{name}: expected a number, got {type(value).__name__}") from None
    if not math.isfinite(number):
        raise ValueError(f"{name}: {value!r} is not a finite number")
    return number


def _entity_id(value: object, name: str) -> int:
    """An entity id: an int (or integral text); ``TypeError`` / ``ValueError`` naming ``name``."""
    number = _number(value, name)
    if isinstance(number, float):
        if not number.is_integer():
            raise ValueError(f"{name}: {value!r} is not an integer")
        return int(number)
    return number


def _check_sizes(entity: object, names: Sequence[str]) -> None:
    """``ValueError`` naming the entity and field when a size is negative."""
    for name in names:
        value = getattr(entity, name)
        if value < 0:
            label = f"{entity.entity_label}_{entity.id}"  # type: ignore[attr-defined]
            raise ValueError(f"{label}.{name} is a size and must be >= 0, got {value!r}")


def _fmt(value: Number) -> str:
    """SpatialLM's number text: ``str(int)`` for bins, ``repr(float)`` for metric values."""
    return str(value) if isinstance(value, int) else repr(float(value))


def rotation_z(angle: float) -> np.ndarray:
    """(3, 3) rotation about +z by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Entity:
    """Shared behaviour: field presets for (un)discretization and translation."""

    entity_label: ClassVar[str]
    _presets: ClassVar[dict[str, str]]
    _xyz_fields: ClassVar[tuple[tuple[str, str, str], ...]]

    def discretize(self, num_bins: int) -> None:
        """In place: metric fields -> integer bins (SpatialLM's ``normalize_and_discretize``)."""
        for name, preset in self._presets.items():
            try:
                setattr(self, name, discretize_value(getattr(self, name), preset, num_bins))
            except ValueError as exc:
                raise ValueError(f"{self.entity_label}_{self.id}.{name}: {exc}") from None

    def undiscretize(self, num_bins: int) -> None:
        """In place: integer bins -> metric fields (SpatialLM's ``undiscretize_and_unnormalize``)."""
        for name, preset in self._presets.items():
            setattr(self, name, undiscretize_value(getattr(self, name), preset, num_bins))

    def translate(self, offset: Sequence[float]) -> None:
        """In place: add ``offset`` (3,) metres to every position field."""
        off = np.asarray(offset, dtype=float).reshape(-1)
        if off.shape != (3,):
            raise ValueError(f"translate offset must have 3 values (x, y, z), got shape {off.shape}")
        if not np.all(np.isfinite(off)):
            raise ValueError(f"translate offset must be finite, got {off.tolist()}")
        for triple in self._xyz_fields:
            for name, delta in zip(triple, off):
                setattr(self, name, getattr(self, name) + float(delta))


@dataclass
class Wall(_Entity):
    """A wall from corner ``a`` to corner ``b`` (bottom edge, metres), ``height`` up from it."""

    id: int
    ax: Number
    ay: Number
    az: Number
    bx: Number
    by: Number
    bz: Number
    height: Number
    thickness: Number

    entity_label: ClassVar[str] = "wall"
    _presets: ClassVar[dict[str, str]] = {
        "height": "height", "thickness": "height",
        "ax": "world", "ay": "world", "az": "world", "bx": "world", "by": "world", "bz": "world",
    }
    _xyz_fields: ClassVar[tuple[tuple[str, str, str], ...]] = (("ax", "ay", "az"), ("bx", "by", "bz"))

    def __post_init__(self) -> None:
        self.id = _entity_id(self.id, "wall.id")
        for f in fields(self)[1:]:
            setattr(self, f.name, _number(getattr(self, f.name), f"wall.{f.name}"))
        _check_sizes(self, ("height", "thickness"))

    @property
    def length(self) -> float:
        """Horizontal length |b - a| in the xy plane (metres)."""
        return math.hypot(self.bx - self.ax, self.by - self.ay)

    def corners(self) -> np.ndarray:
        """(4, 3) rectangle: a, b, b + height, a + height (SpatialLM's evaluation order)."""
        return np.array(
            [
                [self.ax, self.ay, self.az],
                [self.bx, self.by, self.bz],
                [self.bx, self.by, self.bz + self.height],
                [self.ax, self.ay, self.az + self.height],
            ],
            dtype=float,
        )

    def to_text(self) -> str:
        vals = ",".join(_fmt(getattr(self, f.name)) for f in fields(self)[1:])
        return f"wall_{self.id}=Wall({vals})"


@dataclass
class Door(_Entity):
    """An opening in wall ``wall_id``: centre (metres), ``width`` along the wall, ``height`` up."""

    id: int
    wall_id: int
    position_x: Number
    position_y: Number
    position_z: Number
    width: Number
    height: Number

    entity_label: ClassVar[str] = "door"
    _presets: ClassVar[dict[str, str]] = {
        "width": "width", "height": "height",
        "position_x": "world", "position_y": "world", "position_z": "world",
    }
    _xyz_fields: ClassVar[tuple[tuple[str, str, str], ...]] = (("position_x", "position_y", "position_z"),)

    def __post_init__(self) -> None:
        self.id = _entity_id(self.id, f"{self.entity_label}.id")
        self.wall_id = _entity_id(self.wall_id, f"{self.entity_label}.wall_id")
        for f in fields(self)[2:]:
            setattr(self, f.name, _number(getattr(self, f.name), f"{self.entity_label}.{f.name}"))
        _check_sizes(self, ("width", "height"))

    @property
    def center(self) -> np.ndarray:
        """(3,) centre in metres."""
        return np.array([self.position_x, self.position_y, self.position_z], dtype=float)

    def corners(self, wall: Wall) -> np.ndarray:
        """(4, 3) rectangle of the opening in the plane of ``wall`` (SpatialLM's evaluation order):
        bottom-start, bottom-end, top-end, top-start, "start -> end" along the wall direction a -> b.
        A zero-length wall gives a zero direction (all four corners then lie on one vertical line).
        """
        direction = np.array([wall.bx - wall.ax, wall.by - wall.ay], dtype=float)
        length = float(np.linalg.norm(direction))
        unit = direction / length if length > 0 else np.zeros(2)
        half = 0.5 * np.concatenate([unit * self.width, [self.height]])
        start, end = self.center - half, self.center + half
        return np.array(
            [
                [start[0], start[1], start[2]],
                [end[0], end[1], start[2]],
                [end[0], end[1], end[2]],
                [start[0], start[1], end[2]],
            ]
        )

    def to_text(self) -> str:
        vals = ",".join(_fmt(getattr(self, f.name)) for f in fields(self)[2:])
        label = self.entity_label
        # SpatialLM writes opening and box ids modulo 1000.
        return f"{label}_{self.id % 1000}={label.capitalize()}(wall_{self.wall_id},{vals})"


@dataclass
class Window(Door):
    """A window; same fields and geometry as :class:`Door`."""

    entity_label: ClassVar[str] = "window"


@dataclass
class Bbox(_Entity):
    """An oriented box: centre (metres), rotation ``angle_z`` (radians) about +z, full extents
    ``scale_x/y/z`` (metres, >= 0) along its own axes. A negative scale is a ``ValueError`` (SpatialLM
    would store its absolute value, which scores a box of the wrong sign as a perfect match)."""

    id: int
    class_name: str
    position_x: Number
    position_y: Number
    position_z: Number
    angle_z: Number
    scale_x: Number
    scale_y: Number
    scale_z: Number

    entity_label: ClassVar[str] = "bbox"
    _presets: ClassVar[dict[str, str]] = {
        "position_x": "world", "position_y": "world", "position_z": "world",
        "angle_z": "angle", "scale_x": "scale", "scale_y": "scale", "scale_z": "scale",
    }
    _xyz_fields: ClassVar[tuple[tuple[str, str, str], ...]] = (("position_x", "position_y", "position_z"),)

    def __post_init__(self) -> None:
        self.id = _entity_id(self.id, "bbox.id")
        if not isinstance(self.class_name, str):
            raise TypeError(f"bbox_{self.id}.class_name: expected str, got {type(self.class_name).__name__}")
        for f in fields(self)[2:]:
            setattr(self, f.name, _number(getattr(self, f.name), f"bbox.{f.name}"))
        _check_sizes(self, ("scale_x", "scale_y", "scale_z"))

    @property
    def center(self) -> np.ndarray:
        """(3,) centre in metres."""
        return np.array([self.position_x, self.position_y, self.position_z], dtype=float)

    @property
    def scale(self) -> np.ndarray:
        """(3,) full extents in metres."""
        return np.array([self.scale_x, self.scale_y, self.scale_z], dtype=float)

    def rotation(self) -> np.ndarray:
        """(3, 3) rotation matrix about +z by ``angle_z``."""
        return rotation_z(float(self.angle_z))

    def corners(self) -> np.ndarray:
        """(8, 3) corners: bottom face (-x-y, +x-y, +x+y, -x+y in the box frame) then the top face
        in the same order, rotated by ``angle_z`` about the centre."""
        return box_corners(self.center[None], self.scale[None], np.array([float(self.angle_z)]))[0]

    def footprint(self) -> np.ndarray:
        """(4, 2) counter-clockwise xy footprint (the bottom face of :meth:`corners`)."""
        return self.corners()[:4, :2]

    def to_text(self) -> str:
        vals = ",".join(_fmt(getattr(self, f.name)) for f in fields(self)[2:])
        return f"bbox_{self.id % 1000}=Bbox({self.class_name},{vals})"


def box_corners(centers: np.ndarray, scales: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Vectorized corners of z-rotated boxes.

    centers (N, 3) m, scales (N, 3) full extents m, angles (N,) rad -> (N, 8, 3), order as
    :meth:`Bbox.corners`.
    """
    centers = np.asarray(centers, dtype=float).reshape(-1, 3)
    scales = np.asarray(scales, dtype=float).reshape(-1, 3)
    angles = np.asarray(angles, dtype=float).reshape(-1)
    if not (len(centers) == len(scales) == len(angles)):
        raise ValueError(
            f"box_corners: centers {centers.shape}, scales {scales.shape}, angles {angles.shape} differ in N"
        )
    signs = np.array(
        [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
        dtype=float,
    )
    local = 0.5 * signs[None] * scales[:, None, :]  # (N, 8, 3)
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], axis=-1) + centers[:, None, :]


class ParseWarning(NamedTuple):
    """A text line that was skipped (or only partly used): 1-based line number, the line, why."""

    line_number: int
    line: str
    reason: str


Opening = Union[Door, Window]
