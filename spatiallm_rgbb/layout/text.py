"""Parse and write SpatialLM's layout text.

One entity per line::

    wall_0=Wall(ax,ay,az,bx,by,bz,height,thickness)
    door_0=Door(wall_0,position_x,position_y,position_z,width,height)
    window_0=Window(wall_0,position_x,position_y,position_z,width,height)
    bbox_0=Bbox(class_name,position_x,position_y,position_z,angle_z,scale_x,scale_y,scale_z)

Parsing follows SpatialLM's ``Layout.from_str`` line by line, so the same lines are kept and the same
are skipped, with the same values:

* the label is the text before the first ``=``; kind = text before its first ``_``, id = ``int`` of
  the text between its first and second ``_``;
* the values are the text between the first ``(`` and the first ``)``, split on ``,``; when the line
  has no ``)`` SpatialLM's slice drops the line's last character (a truncated ``...,1.25`` reads as
  ``1.2``) and so does this parser; extra values past the expected count are ignored;
* a door/window is kept only when its ``wall_N`` was defined on an earlier line;
* a line of an unknown kind is ignored.

Unlike SpatialLM, nothing is dropped silently: every skipped line (and every line with ignored
values or a missing ``)``) becomes a :class:`~spatiallm_rgbb.layout.entities.ParseWarning`
``(line_number, line, reason)`` in ``layout.warnings`` and, unless ``warn=False``, a
``warnings.warn`` naming the source and the 1-based line number. Blank lines are ignored. Beyond
SpatialLM, a line is also skipped when a number is NaN or infinite or a size (wall height/thickness,
opening width/height, box scale) is negative: those would silently never match or, with SpatialLM's
``abs``, match a box of the wrong sign.

Errors (the documented ones; nothing else is raised for any ``str`` input):

* ``TypeError`` when ``text`` is not a ``str``;
* :class:`LayoutParseError` (a ``ValueError``) with ``strict=True`` at the first line that would give a
  warning; it names the source, the line number and the reason, and keeps them as attributes.
"""

from __future__ import annotations

import os
import warnings
from typing import Optional

from .entities import Bbox, Door, ParseWarning, Wall, Window

_N_VALUES = {"wall": 8, "door": 6, "window": 6, "bbox": 8}


class LayoutParseWarning(UserWarning):
    """Emitted for each layout text line that was skipped or only partly used."""


class LayoutParseError(ValueError):
    """A layout text that cannot be read: ``source`` (file or None), ``line_number`` (1-based or None),
    ``line`` and ``reason``."""

    def __init__(
        self, message: str, source: Optional[str] = None, line_number: Optional[int] = None,
        line: Optional[str] = None, reason: Optional[str] = None,
    ) -> None:
        super().__init__(message)
        self.source, self.line_number, self.line, self.reason = source, line_number, line, reason


def read_layout_text(path, flag: Optional[str] = None) -> str:
    """The text of a layout ``.txt`` file (UTF-8), every error naming the file (and ``flag``, a command's option).

    Raises:
        FileNotFoundError: no such file.
        LayoutParseError: not UTF-8 text; with ``flag`` (a command's input) also a PLY point cloud given where a
            layout belongs (the lenient API reads such a file as text whose lines do not parse).
    """
    path = os.fspath(path)
    where = f"{flag} {path}" if flag else f"layout file {path!r}"
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{where}: no such file")
    with open(path, "rb") as fh:
        raw = fh.read()
    if flag and (raw[:4] == b"ply\n" or raw[:5] == b"ply\r\n"):
        raise LayoutParseError(f"{where}: is a PLY point cloud, not a layout text file (wall_0=Wall(...) lines)",
                               source=path)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise LayoutParseError(f"{where}: is not UTF-8 layout text (byte {exc.start}: {exc.reason})",
                               source=path) from None


def _parse_line(line: str, wall_ids: set[int]) -> tuple[object, list[str]]:
    """Parse one line -> (entity or None, notes). Raises ValueError/IndexError/TypeError on lines
    SpatialLM would skip; returns (None, [reason]) for lines it ignores without an exception."""
    notes: list[str] = []
    label = line.split("=")[0]
    parts = label.split("_")
    if len(parts) < 2:
        raise ValueError(f"label {label.strip()!r} is not of the form kind_id")
    try:
        entity_id = int(parts[1])
    except ValueError:
        raise ValueError(f"label {label.strip()!r}: id {parts[1]!r} is not an integer") from None
    kind = parts[0]
    if kind not in _N_VALUES:
        return None, [f"unknown entity kind {kind!r} (expected wall, door, window or bbox)"]

    start, end = line.find("("), line.find(")")
    if end < 0:
        notes.append("no closing ')': read as SpatialLM does, with the line's last character dropped")
    params = line[start + 1 : end].split(",")
    expected = _N_VALUES[kind]
    if len(params) < expected:
        raise ValueError(f"{kind} needs {expected} values, found {len(params)}")
    if len(params) > expected:
        notes.append(f"{kind} has {len(params)} values, expected {expected}; the extra ones are ignored")

    if kind == "wall":
        entity = Wall(entity_id, *params[:8])
        wall_ids.add(entity_id)
        return entity, notes
    if kind in ("door", "window"):
        ref = params[0].split("_")
        if len(ref) < 2:
            raise ValueError(f"{kind} wall reference {params[0]!r} is not of the form wall_N")
        wall_id = int(ref[1])
        if wall_id not in wall_ids:
            return None, [f"{kind} refers to wall_{wall_id}, which is not defined on an earlier line"]
        cls = Door if kind == "door" else Window
        return cls(entity_id, wall_id, *params[1:6]), notes
    return Bbox(entity_id, params[0], *params[1:8]), notes


def parse_entities(
    text: str, source: Optional[str] = None, warn: bool = True, strict: bool = False
) -> tuple[list[Wall], list[Door], list[Window], list[Bbox], list[ParseWarning]]:
    """Parse layout text line by line -> ``(walls, doors, windows, bboxes, warnings)`` in file order.

    ``source`` (e.g. a file path) is named in warnings and errors; line numbers are 1-based lines of
    ``text`` split on ``\\n``. ``strict=True`` raises :class:`LayoutParseError` instead of a warning.
    :meth:`spatiallm_rgbb.layout.scene.Layout.from_text` wraps the result in a ``Layout``.
    """
    if not isinstance(text, str):
        raise TypeError(f"layout text must be str, got {type(text).__name__}")
    where = source if source is not None else "<layout text>"
    walls: list[Wall] = []
    doors: list[Door] = []
    windows: list[Window] = []
    bboxes: list[Bbox] = []
    notes_out: list[ParseWarning] = []
    wall_ids: set[int] = set()
    for number, line in enumerate(text.split("\n"), start=1):
        if not line.strip():
            continue
        try:
            entity, notes = _parse_line(line, wall_ids)
        except (ValueError, IndexError, TypeError, OverflowError) as exc:
            entity, notes = None, [f"skipped: {exc}"]
        if entity is None:
            notes = [n if n.startswith("skipped") else f"skipped: {n}" for n in notes]
        elif isinstance(entity, Wall):
            walls.append(entity)
        elif isinstance(entity, Window):
            windows.append(entity)
        elif isinstance(entity, Door):
            doors.append(entity)
        else:
            bboxes.append(entity)  # type: ignore[arg-type]
        for note in notes:
            message = f"{where}:{number}: {note}: {line.strip()!r}"
            if strict:
                raise LayoutParseError(message, source=source, line_number=number, line=line, reason=note)
            notes_out.append(ParseWarning(number, line, note))
            if warn:
                warnings.warn(message, LayoutParseWarning, stacklevel=4)
    return walls, doors, windows, bboxes, notes_out
