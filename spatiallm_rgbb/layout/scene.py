"""The :class:`Layout` container: a scene's walls, doors, windows and boxes, with its parse warnings.

Parsing and writing the text is :mod:`spatiallm_rgbb.layout.text` (line rules) and
:meth:`Layout.from_text` / :meth:`Layout.to_text`; the entities are :mod:`spatiallm_rgbb.layout.entities`.
Units: metres (radians for box angles), z up.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .entities import Bbox, Door, Opening, ParseWarning, Wall, Window, box_corners, rotation_z
from .text import parse_entities, read_layout_text


@dataclass
class Layout:
    """A scene: lists of walls, doors, windows and boxes, plus parse warnings and the text's source."""

    walls: list[Wall] = field(default_factory=list)
    doors: list[Door] = field(default_factory=list)
    windows: list[Window] = field(default_factory=list)
    bboxes: list[Bbox] = field(default_factory=list)
    warnings: list[ParseWarning] = field(default_factory=list)
    source: Optional[str] = None

    # -- text ------------------------------------------------------------------------------------
    @classmethod
    def from_text(
        cls, text: str, source: Optional[str] = None, warn: bool = True, strict: bool = False
    ) -> "Layout":
        """Parse SpatialLM layout text (see :mod:`spatiallm_rgbb.layout.text` for the rules).

        Lenient by default, as SpatialLM: a malformed line (wrong count, not a number, NaN/inf, a
        negative size, ...) is skipped and recorded in ``layout.warnings`` (and warned unless
        ``warn=False``). ``strict=True`` raises :class:`LayoutParseError` (a ``ValueError``) naming
        ``source`` and the line number at the first line that would give a warning.
        """
        walls, doors, windows, bboxes, notes = parse_entities(text, source=source, warn=warn, strict=strict)
        return cls(walls, doors, windows, bboxes, notes, source)

    @classmethod
    def from_file(cls, path: str, warn: bool = True, strict: bool = False) -> "Layout":
        """Read and parse a layout ``.txt`` file (UTF-8); warnings and errors name the file.

        Raises ``FileNotFoundError`` (no such file) or :class:`LayoutParseError` (not UTF-8 text;
        a malformed line with ``strict=True``).
        """
        path = os.fspath(path)
        return cls.from_text(read_layout_text(path), source=str(path), warn=warn, strict=strict)

    def to_text(self) -> str:
        """SpatialLM's text: walls, doors, windows, boxes, one per line, joined by newlines."""
        return "\n".join(e.to_text() for e in self.entities())

    # -- access ----------------------------------------------------------------------------------
    def entities(self) -> list:
        """All entities in SpatialLM's order: walls, doors, windows, boxes."""
        return [*self.walls, *self.doors, *self.windows, *self.bboxes]

    def copy(self) -> "Layout":
        """Deep copy."""
        return copy.deepcopy(self)

    def wall_lookup(self) -> dict[int, Wall]:
        """``{wall.id: wall}`` (a repeated id maps to the last wall with it, as in SpatialLM)."""
        return {w.id: w for w in self.walls}

    def wall_of(self, opening: Opening) -> Optional[Wall]:
        """The wall a door/window is attached to, or ``None`` when no wall has its ``wall_id``."""
        return self.wall_lookup().get(opening.wall_id)

    def opening_corners(self, opening: Opening) -> np.ndarray:
        """(4, 3) rectangle of a door/window in its wall's plane; ``KeyError`` if the wall is missing."""
        wall = self.wall_of(opening)
        if wall is None:
            raise KeyError(
                f"{opening.entity_label}_{opening.id} refers to wall_{opening.wall_id}, which is not in this layout"
            )
        return opening.corners(wall)

    def box_corners(self) -> np.ndarray:
        """(N, 8, 3) corners of all boxes (N = len(bboxes)), order as :meth:`Bbox.corners`."""
        if not self.bboxes:
            return np.zeros((0, 8, 3))
        return box_corners(
            np.array([b.center for b in self.bboxes]),
            np.array([b.scale for b in self.bboxes]),
            np.array([float(b.angle_z) for b in self.bboxes]),
        )

    def to_boxes(self) -> list[dict]:
        """SpatialLM's ``Layout.to_boxes`` view: one dict per entity with ``id``, ``class``
        (wall/door/window/bbox), ``label`` (class name for boxes), ``center`` (3,), ``rotation`` (3, 3)
        and ``scale`` (3,). Walls have zero thickness and their centre at half height; ids are offset
        by 1000 (doors), 2000 (windows), 3000 (boxes); openings whose wall is missing are left out."""
        out: list[dict] = []
        lookup: dict[int, tuple[Wall, float]] = {}
        for w in self.walls:
            a = np.array([w.ax, w.ay, w.az], dtype=float)
            b = np.array([w.bx, w.by, w.bz], dtype=float)
            angle = math.atan2(b[1] - a[1], b[0] - a[0])
            lookup[w.id] = (w, angle)
            out.append({
                "id": w.id, "class": "wall", "label": "wall",
                "center": (a + b) * 0.5 + np.array([0.0, 0.0, 0.5 * w.height]),
                "rotation": rotation_z(angle),
                "scale": np.array([np.linalg.norm(a - b), 0.0, w.height], dtype=float),
            })
        for o in [*self.doors, *self.windows]:
            if o.wall_id not in lookup:
                continue
            wall, angle = lookup[o.wall_id]
            prefix = 1000 if o.entity_label == "door" else 2000
            out.append({
                "id": o.id + prefix, "class": o.entity_label, "label": o.entity_label,
                "center": o.center, "rotation": rotation_z(angle),
                "scale": np.array([o.width, wall.thickness, o.height], dtype=float),
            })
        for b in self.bboxes:
            out.append({
                "id": b.id + 3000, "class": "bbox", "label": b.class_name,
                "center": b.center, "rotation": b.rotation(), "scale": b.scale,
            })
        return out

    # -- transforms (in place, return self) ------------------------------------------------------
    def translate(self, offset: Sequence[float]) -> "Layout":
        """In place: move every entity by ``offset`` (3,) metres; returns ``self``. Use the input
        cloud's minimum corner to bring SpatialLM predictions back to the input frame."""
        for e in self.entities():
            e.translate(offset)
        return self

    def discretize(self, num_bins: int) -> "Layout":
        """In place: metric values -> integer bins; returns ``self``."""
        for e in self.entities():
            e.discretize(num_bins)
        return self

    def undiscretize(self, num_bins: int) -> "Layout":
        """In place: integer bins -> metric values; returns ``self``."""
        for e in self.entities():
            e.undiscretize(num_bins)
        return self


def parse_layout(text: str, source: Optional[str] = None, warn: bool = True, strict: bool = False) -> Layout:
    """Parse SpatialLM layout text into a :class:`Layout`; same as :meth:`Layout.from_text`."""
    return Layout.from_text(text, source=source, warn=warn, strict=strict)


def layout_to_text(layout: Layout) -> str:
    """SpatialLM's text for ``layout`` (same as :meth:`Layout.to_text`)."""
    return layout.to_text()
