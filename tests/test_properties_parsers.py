"""Property tests (hypothesis) for the parsers a user feeds: the layout text parser and the PLY reader.

* layout text: random text / bytes and mutated valid lines never raise anything but the documented errors
  (lenient: nothing; ``strict=True``: :class:`LayoutParseError`; a file that is not UTF-8: LayoutParseError), every
  entity kept has finite numbers and non-negative sizes, and writing then re-reading is stable;
* PLY: every truncation and random byte mutations of a real open3d-written PLY (binary and ASCII) either read as
  a cloud of finite points of the declared count or raise ``ValueError`` naming the file.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import fields

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spatiallm_rgbb.data.ply import check_ply, read_point_cloud, write_point_cloud
from spatiallm_rgbb.layout import Bbox, Door, Layout, LayoutParseError, Wall, parse_layout

VALID_LINES = [
    "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)",
    "wall_1=Wall(4,0,0,4,3,0,25,2)",
    "door_0=Door(wall_0,1.0,0.0,1.0,0.9,2.0)",
    "window_0=Window(wall_1,4.0,1.5,1.5,1.2,1.0)",
    "bbox_0=Bbox(sofa,2.0,1.5,0.4,0.0,2.0,0.9,0.8)",
    "bbox_1=Bbox(dining_chair,3,2,4,-12,5,5,9)",
]
NUMBER_SWAPS = ["nan", "-nan", "inf", "-inf", "1e999", "-1", "-0.5", "", "x", "1e-400", "0x10", "1_0", "+3", "٣"]
SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SIZES = {Wall: ("height", "thickness"), Door: ("width", "height"), Bbox: ("scale_x", "scale_y", "scale_z")}


def _check_layout(layout: Layout, text: str) -> None:
    """The invariants every parse result keeps."""
    n_lines = len(text.split("\n"))
    for w in layout.warnings:
        assert 1 <= w.line_number <= n_lines and w.reason
    for e in layout.entities():
        numbers = [getattr(e, f.name) for f in fields(e) if f.name not in ("id", "wall_id", "class_name")]
        assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in numbers), e
        kind = Door if isinstance(e, Door) else type(e)
        assert all(getattr(e, name) >= 0 for name in SIZES[kind]), e
    for o in [*layout.doors, *layout.windows]:
        assert o.wall_id in {w.id for w in layout.walls}


def _parse_all_ways(text: str) -> Layout:
    layout = parse_layout(text, source="prop.txt", warn=False)  # lenient: never raises on str input
    _check_layout(layout, text)
    try:
        strict = parse_layout(text, source="prop.txt", strict=True)
    except LayoutParseError as exc:
        assert layout.warnings, "strict raised where lenient parsing had no warning"
        assert "prop.txt:" in str(exc) and exc.line_number == layout.warnings[0].line_number
    else:
        assert not layout.warnings and strict.to_text() == layout.to_text()
    # writing and re-reading is stable (ids of openings / boxes are written modulo 1000, as SpatialLM does)
    again = parse_layout(layout.to_text(), warn=False)
    assert not again.warnings and again.to_text() == parse_layout(again.to_text(), warn=False).to_text()
    return layout


@SETTINGS
@given(st.text(max_size=300))
def test_random_text_gives_only_documented_errors(text):
    _parse_all_ways(text)


@SETTINGS
@given(st.lists(st.sampled_from(VALID_LINES), min_size=1, max_size=6), st.text(
    alphabet=st.sampled_from("wallboxdWin_=(),.0123456789-+eE naif\t"), max_size=40))
def test_valid_lines_with_noise_lines(lines, noise):
    _parse_all_ways("\n".join(lines + [noise]))


@st.composite
def mutated_lines(draw):
    lines = draw(st.lists(st.sampled_from(VALID_LINES), min_size=1, max_size=5))
    out = []
    for line in lines:
        op = draw(st.sampled_from(["keep", "swap_number", "delete", "insert", "truncate"]))
        if op == "swap_number":
            head, _, body = line.partition("(")
            values = body.rstrip(")").split(",")
            i = draw(st.integers(0, len(values) - 1))
            values[i] = draw(st.sampled_from(NUMBER_SWAPS))
            line = f"{head}({','.join(values)})"
        elif op == "delete":
            i = draw(st.integers(0, len(line) - 1))
            line = line[:i] + line[i + 1 :]
        elif op == "insert":
            i = draw(st.integers(0, len(line)))
            line = line[:i] + draw(st.sampled_from(list("=(),_-.e9 \x00\r"))) + line[i:]
        elif op == "truncate":
            line = line[: draw(st.integers(0, len(line)))]
        out.append(line)
    return "\n".join(out)


@SETTINGS
@given(mutated_lines())
def test_mutated_valid_lines_give_only_documented_errors(text):
    layout = _parse_all_ways(text)
    kept = len(layout.entities())
    assert kept + sum(w.reason.startswith("skipped") for w in layout.warnings) == len([x for x in text.split("\n")
                                                                                    if x.strip()])


@SETTINGS
@given(st.binary(max_size=300))
def test_random_bytes_file_gives_only_documented_errors(data):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bytes.txt")
        with open(path, "wb") as fh:
            fh.write(data)
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            with pytest.raises(LayoutParseError, match="bytes.txt.*not UTF-8"):
                Layout.from_file(path, warn=False)
            return
        layout = Layout.from_file(path, warn=False)
        _check_layout(layout, text)


# -- PLY -------------------------------------------------------------------------------------------------------
N_POINTS = 8


@pytest.fixture(scope="module")
def ply_bytes():
    rng = np.random.default_rng(0)
    points = rng.random((N_POINTS, 3)) * 3.0
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, ascii_ in (("binary", False), ("ascii", True)):
            path = write_point_cloud(os.path.join(tmp, f"{kind}.ply"), points, groups=rng.integers(0, 4, N_POINTS),
                                     ascii=ascii_)
            with open(path, "rb") as fh:
                out[kind] = fh.read()
    return out


def _read_or_error(data: bytes) -> None:
    """Reading ``data`` as a PLY gives finite points of the declared count, or a ValueError naming the file."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scan.ply")
        with open(path, "wb") as fh:
            fh.write(data)
        try:
            cloud = read_point_cloud(path, nonfinite="error")
        except ValueError as exc:
            assert path in str(exc), str(exc)
            return
        assert cloud.points.ndim == 2 and cloud.points.shape[1] == 3
        assert cloud.points.shape[0] == check_ply(path) and np.isfinite(cloud.points).all()


@pytest.mark.parametrize("kind", ["binary", "ascii"])
def test_every_truncation_reads_or_names_the_file(ply_bytes, kind):
    data = ply_bytes[kind]
    body = data.index(b"end_header\n") + len(b"end_header\n")
    cuts = sorted(set(range(0, body + 1, 7)) | set(range(body, len(data))))
    for cut in cuts:
        _read_or_error(data[:cut])
    _read_or_error(data)  # the whole file reads


@pytest.mark.parametrize("kind", ["binary", "ascii"])
def test_byte_mutations_read_or_name_the_file(ply_bytes, kind):
    data = ply_bytes[kind]

    @settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.lists(st.tuples(st.integers(0, len(data) - 1), st.integers(0, 255)), min_size=1, max_size=4))
    def check(mutations):
        buf = bytearray(data)
        for pos, value in mutations:
            buf[pos] = value
        _read_or_error(bytes(buf))

    check()


@pytest.mark.parametrize("kind", ["binary", "ascii"])
def test_nonfinite_coordinates_are_reported(ply_bytes, kind, tmp_path):
    data = ply_bytes[kind]
    if kind == "ascii":
        head, body = data.split(b"end_header\n")
        lines = body.split(b"\n")
        lines[3] = b"nan " + lines[3].split(b" ", 1)[1]
        data = head + b"end_header\n" + b"\n".join(lines)
    else:
        start = data.index(b"end_header\n") + len(b"end_header\n")
        row = 3 * 4 + 3 + 4  # xyz float32, rgb uchar, group int32
        data = data[: start + 3 * row] + np.float32(np.inf).tobytes() + data[start + 3 * row + 4 :]
    path = tmp_path / "scan.ply"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=r"scan\.ply: 1 of 8 points have NaN/inf coordinates \(first at row 3\)"):
        read_point_cloud(path, nonfinite="error")
