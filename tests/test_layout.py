"""Tests of the SpatialLM layout language: parse/serialize, warnings, discretization, geometry."""

import math
import warnings

import numpy as np
import pytest

from spatiallm_rgbb.layout import (
    ARKITSCENES_17,
    LAYOUT_CLASSES,
    SPATIALLM_59,
    SPATIALLM_EVAL_20,
    Bbox,
    Door,
    Layout,
    LayoutParseWarning,
    Wall,
    Window,
    box_corners,
    discretize_value,
    grid_size,
    undiscretize_value,
)

METRIC = (
    "wall_0=Wall(1.0,2.0,0.0,4.5,2.0,0.0,2.8,0.2)\n"
    "wall_1=Wall(4.5,2.0,0.0,4.5,6.0,0.0,2.8,0.2)\n"
    "door_0=Door(wall_0,2.0,2.0,1.0,0.9,2.0)\n"
    "window_0=Window(wall_1,4.5,4.0,1.5,1.2,1.0)\n"
    "bbox_0=Bbox(sofa,2.0,3.0,0.4,1.5707963267948966,2.0,0.9,0.8)\n"
    "bbox_1=Bbox(dining_table,3.25,4.125,0.375,-0.5,1.6,0.8,0.75)"
)
BINS = (
    "wall_0=Wall(40,80,0,180,80,0,140,10)\n"
    "door_0=Door(wall_0,80,80,40,45,100)\n"
    "bbox_0=Bbox(bed,120,120,20,640,100,80,30)"
)


def parse(text, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LayoutParseWarning)
        return Layout.from_text(text, **kw)


def test_round_trip_metric_and_bins_exact():
    layout = Layout.from_text(METRIC)
    assert layout.warnings == []
    assert (len(layout.walls), len(layout.doors), len(layout.windows), len(layout.bboxes)) == (2, 1, 1, 2)
    assert layout.to_text() == METRIC
    assert Layout.from_text(BINS).to_text() == BINS
    b = layout.bboxes[1]
    assert (b.class_name, b.position_x, b.angle_z, b.scale_z) == ("dining_table", 3.25, -0.5, 0.75)
    d = layout.doors[0]
    assert (d.wall_id, d.width, d.height) == (0, 0.9, 2.0)


def test_serialize_order_and_id_modulo_like_spatiallm():
    layout = Layout(
        bboxes=[Bbox(1234, "tv", 1.0, 1.0, 1.0, 0.0, 0.5, 0.1, 0.4)],
        doors=[Door(1002, 3, 1.0, 2.0, 1.0, 0.8, 2.0)],
        walls=[Wall(3, 0, 0, 0, 1, 0, 0, 2, 0)],
    )
    assert layout.to_text().split("\n") == [
        "wall_3=Wall(0,0,0,1,0,0,2,0)",
        "door_2=Door(wall_3,1.0,2.0,1.0,0.8,2.0)",
        "bbox_234=Bbox(tv,1.0,1.0,1.0,0.0,0.5,0.1,0.4)",
    ]
    with pytest.raises(ValueError, match="bbox_1234.scale_x"):  # SpatialLM's abs() would hide the sign
        Bbox(1234, "tv", 1.0, 1.0, 1.0, 0.0, -0.5, 0.1, 0.4)


def test_bad_lines_skipped_and_reported_with_source_and_line():
    text = (
        "wall_0=Wall(0,0,0,4,0,0,2.5,0.1)\n"
        "door_0=Door(wall_7,1,0,1,0.8,2)\n"  # wall_7 unknown
        "window_0=Window(wall_0,2,0,1.5,1)\n"  # too few values
        "\n"
        "garbage line\n"
        "floor_0=Floor(1,2,3)\n"  # unknown kind
        "bbox_x=Bbox(chair,1,1,1,0,1,1,1)\n"  # bad id
        "bbox_1=Bbox(chair,1,1,abc,0,1,1,1)\n"  # bad number
        "door_1=Door(wall_0,1,0,1,0.8,2)\n"
    )
    with pytest.warns(LayoutParseWarning) as record:
        layout = Layout.from_text(text, source="scene_a.txt")
    assert len(layout.walls) == 1 and len(layout.doors) == 1 and layout.doors[0].id == 1
    assert not layout.windows and not layout.bboxes
    assert [w.line_number for w in layout.warnings] == [2, 3, 5, 6, 7, 8]
    assert all(w.reason.startswith("skipped") for w in layout.warnings)
    assert "wall_7" in layout.warnings[0].reason
    assert "6 values, found 5" in layout.warnings[1].reason
    messages = [str(r.message) for r in record]
    assert messages[0].startswith("scene_a.txt:2:")
    assert len(messages) == 6


def test_door_before_its_wall_is_skipped_like_spatiallm():
    layout = parse("door_0=Door(wall_0,1,0,1,0.8,2)\nwall_0=Wall(0,0,0,4,0,0,2.5,0.1)")
    assert layout.doors == [] and len(layout.walls) == 1
    assert layout.warnings[0].line_number == 1


def test_missing_close_paren_drops_last_char_like_spatiallm():
    layout = parse("bbox_0=Bbox(sofa,1,2,0.5,0,2,1,15")
    assert layout.bboxes[0].scale_z == 1  # "15" read as "1": SpatialLM's line[start:-1] slice
    assert "closing" in layout.warnings[0].reason and not layout.warnings[0].reason.startswith("skipped")


def test_extra_values_ignored_and_noted():
    layout = parse("wall_0=Wall(0,0,0,4,0,0,2.5,0.1,9,9)")
    assert layout.walls[0].thickness == 0.1
    assert "extra" in layout.warnings[0].reason


def test_discretization_known_bins():
    assert grid_size(1280) == 0.025
    assert discretize_value(0.3, "world", 1280) == 12
    assert discretize_value(1.0, "world", 1280) == 40
    assert discretize_value(-0.5, "world", 1280) == 0  # int() truncates toward 0, then clip
    assert discretize_value(40.0, "world", 1280) == 1279  # clipped to num_bins - 1
    assert discretize_value(0.0, "angle", 1280) == 640
    assert discretize_value(1.0, "world", 1280) == 40
    assert discretize_value(0.0249, "world", 1280) == 0  # floor, no half-bin rounding
    assert undiscretize_value(640, "angle", 1280) == pytest.approx(0.0, abs=1e-12)
    assert undiscretize_value(12, "world", 1280) == pytest.approx(0.3)
    assert undiscretize_value(100, "scale", 1280) == pytest.approx(100 / 1280 * 20)
    with pytest.raises(ValueError, match="non-finite"):
        discretize_value(float("nan"), "world", 1280)
    with pytest.raises(ValueError, match="num_bins"):
        grid_size(0)


def test_layout_discretize_undiscretize_translate():
    layout = parse(BINS).undiscretize(1280)
    w = layout.walls[0]
    assert (w.ax, w.bx, w.height, w.thickness) == pytest.approx((1.0, 4.5, 140 / 1280 * 25.6, 0.2))
    b = layout.bboxes[0]
    assert b.angle_z == pytest.approx(0.0, abs=1e-12)
    assert b.scale_x == pytest.approx(100 / 1280 * 20)
    layout.translate([1.0, -2.0, 0.5])
    assert (w.ax, w.ay, w.az, w.bz) == pytest.approx((2.0, 0.0, 0.5, 0.5))
    assert (b.position_x, b.position_y, b.position_z) == pytest.approx((4.0, 1.0, 1.0))
    assert layout.doors[0].position_z == pytest.approx(1.5)
    assert w.height == pytest.approx(140 / 1280 * 25.6)  # sizes do not move
    back = parse(BINS).undiscretize(1280).discretize(1280)
    assert back.to_text() == BINS
    with pytest.raises(ValueError, match="3 values"):
        layout.translate([1.0, 2.0])


def test_wall_and_opening_rectangles():
    layout = parse(METRIC)
    wall = layout.walls[0]
    np.testing.assert_allclose(wall.corners(), [[1, 2, 0], [4.5, 2, 0], [4.5, 2, 2.8], [1, 2, 2.8]])
    assert wall.length == pytest.approx(3.5)
    door = layout.doors[0]
    assert layout.wall_of(door) is wall
    np.testing.assert_allclose(
        layout.opening_corners(door), [[1.55, 2, 0], [2.45, 2, 0], [2.45, 2, 2], [1.55, 2, 2]]
    )
    window = layout.windows[0]  # on wall_1 which runs +y
    np.testing.assert_allclose(
        layout.opening_corners(window), [[4.5, 3.4, 1], [4.5, 4.6, 1], [4.5, 4.6, 2], [4.5, 3.4, 2]]
    )
    orphan = Window(0, 9, 0, 0, 0, 1, 1)
    assert layout.wall_of(orphan) is None
    with pytest.raises(KeyError, match="wall_9"):
        layout.opening_corners(orphan)


def test_box_corners_rotation_and_vectorized():
    b = Bbox(0, "sofa", 1.0, 2.0, 0.5, math.pi / 2, 2.0, 1.0, 1.0)
    c = b.corners()
    assert c.shape == (8, 3)
    # x-extent 2 rotated onto y: footprint spans x in [0.5, 1.5], y in [1, 3]
    np.testing.assert_allclose(c.min(axis=0), [0.5, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(c.max(axis=0), [1.5, 3.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(c[0], [1.5, 1.0, 0.0], atol=1e-12)  # local (-1,-1,-1) -> rotated
    layout = parse(METRIC)
    all_c = layout.box_corners()
    assert all_c.shape == (2, 8, 3)
    np.testing.assert_allclose(all_c[1], layout.bboxes[1].corners())
    assert Layout().box_corners().shape == (0, 8, 3)
    with pytest.raises(ValueError, match="differ"):
        box_corners(np.zeros((2, 3)), np.ones((1, 3)), np.zeros(2))


def test_to_boxes_like_spatiallm():
    boxes = parse(METRIC).to_boxes()
    assert [b["id"] for b in boxes] == [0, 1, 1000, 2000, 3000, 3001]
    wall = boxes[0]
    np.testing.assert_allclose(wall["center"], [2.75, 2.0, 1.4])
    np.testing.assert_allclose(wall["scale"], [3.5, 0.0, 2.8])
    np.testing.assert_allclose(boxes[3]["rotation"][:2, 0], [0.0, 1.0], atol=1e-12)  # wall_1 along +y
    assert boxes[4]["label"] == "sofa" and boxes[4]["class"] == "bbox"


def test_entity_errors_and_copy():
    with pytest.raises(ValueError):
        Wall(0, "x", 0, 0, 1, 0, 0, 2, 0)
    layout = parse(METRIC)
    dup = layout.copy().translate([1, 0, 0])
    assert dup.walls[0].ax == 2.0 and layout.walls[0].ax == 1.0


def test_category_lists():
    assert len(SPATIALLM_59) == 59 and "micro-wave_oven" in SPATIALLM_59
    assert len(SPATIALLM_EVAL_20) == 20 and "dining table" in SPATIALLM_EVAL_20
    assert LAYOUT_CLASSES == ("wall", "door", "window")
    assert len(ARKITSCENES_17) == 17
