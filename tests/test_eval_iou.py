"""Known-answer tests of the 3D box IoU, the thin-plane 2D IoU and SpatialLM-style matching."""

import math

import numpy as np
import pytest

from spatiallm_rgbb.eval.iou import (
    DegeneratePlaneError,
    box_iou_3d,
    box_iou_matrix,
    plane_iou_2d,
    plane_iou_matrix,
    planes_parallel_and_close,
    with_minimum_scale,
)
from spatiallm_rgbb.eval.matching import EvalTuple, masked_mean_f1, match
from spatiallm_rgbb.layout import Bbox, Door, Wall


def box(x=0.0, y=0.0, z=0.5, angle=0.0, sx=1.0, sy=1.0, sz=1.0, name="chair"):
    return Bbox(0, name, x, y, z, angle, sx, sy, sz)


def wall(ax, ay, bx, by, h=2.0, z=0.0):
    return Wall(0, ax, ay, z, bx, by, z, h, 0.2)


# ---- boxes ---------------------------------------------------------------------------------------
def test_identical_and_rotated_square_footprint_is_one():
    a = box(1.0, 2.0, 0.4, 0.3, 1.2, 1.2, 0.8)
    assert box_iou_3d(a, a) == 1.0
    assert box_iou_3d(a, box(1.0, 2.0, 0.4, 0.3 + math.pi / 2, 1.2, 1.2, 0.8)) == 1.0


def test_rotated_rectangle_by_90_is_not_one():
    # 2 x 1 footprint vs itself turned 90 deg: overlap 1 x 1 = 1, union 3 -> 1/3 (rounded to 5 decimals)
    assert box_iou_3d(box(sx=2.0, sy=1.0), box(angle=math.pi / 2, sx=2.0, sy=1.0)) == 0.33333


def test_touching_boxes_zero():
    assert box_iou_3d(box(0.0), box(1.0)) == 0.0
    assert box_iou_3d(box(0.0), box(3.0)) == 0.0


def test_nested_boxes_volume_ratio():
    big = box(0, 0, 1.0, 0.0, 2.0, 2.0, 2.0)
    small = box(0.2, -0.3, 0.5, 0.7, 1.0, 1.0, 1.0)  # same floor, inside the big box
    assert box_iou_3d(small, big) == pytest.approx(1.0 / 8.0)


def test_45_degree_square_known_overlap():
    # unit square vs itself at 45 deg: intersection octagon 2(sqrt2 - 1), IoU = 1 / sqrt 2
    assert box_iou_3d(box(), box(angle=math.pi / 4)) == round(1 / math.sqrt(2), 5)


def test_z_convention_of_official_bbox_package_and_corrected():
    a = box(z=1.0, sz=2.0)  # true z [0, 2]
    b = box(z=1.5, sz=1.0)  # true z [1, 2]
    assert box_iou_3d(a, b, corrected_z=True) == 0.5  # 1 / (2 + 1 - 1)
    # bbox 0.9.4 overlaps [cz - h, cz]: [-1, 1] and [0.5, 1.5] -> 0.5; 0.5 / (2 + 1 - 0.5) = 0.2
    assert box_iou_3d(a, b) == 0.2
    # equal bottoms: both conventions agree
    assert box_iou_3d(box(z=1.0, sz=2.0), box(z=0.5, sz=1.0)) == box_iou_3d(
        box(z=1.0, sz=2.0), box(z=0.5, sz=1.0), corrected_z=True
    ) == 0.5


def test_degenerate_boxes_use_minimum_scale():
    flat = box(sx=0.0, sy=0.0, sz=0.0)
    assert box_iou_3d(flat, flat) == 0.0  # zero volume: 0/0 -> 0 as in bbox
    a, b = with_minimum_scale([flat, box(0.05, sx=0.0, sy=0.0, sz=0.0)])
    assert (a.scale_x, a.scale_y, a.scale_z) == (0.1, 0.1, 0.1)
    assert box_iou_3d(a, a) == 1.0
    assert box_iou_3d(a, b) == pytest.approx(0.5 / 1.5, abs=1e-5)
    assert flat.scale_x == 0.0  # originals untouched


def test_box_iou_matrix_layout():
    preds = [box(0.0), box(5.0), box(0.0, angle=math.pi / 4)]
    gts = [box(5.0), box(0.0)]
    m = box_iou_matrix(preds, gts)
    assert m.shape == (3, 2) and m.dtype == np.float64
    np.testing.assert_allclose(m, [[0, 1], [1, 0], [0, 0.70711]])
    assert box_iou_matrix([], gts).shape == (0, 2)


# ---- planes --------------------------------------------------------------------------------------
def test_coplanar_walls_partial_overlap():
    a, b = wall(0, 0, 4, 0), wall(2, 0, 6, 0)
    assert plane_iou_2d(a.corners(), b.corners()) == pytest.approx(4.0 / 12.0)
    # reversed direction and different height: overlap 2 x 1.5 = 3, union 8 + 4.5 - 3 = 9.5
    assert plane_iou_2d(wall(4, 0, 0, 0).corners(), wall(2, 0, 5, 0, h=1.5).corners()) == pytest.approx(3 / 9.5)


def test_non_parallel_walls_zero_and_small_angle_kept():
    a = wall(0, 0, 4, 0)
    assert plane_iou_2d(a.corners(), wall(2, -2, 2, 2).corners()) == 0.0
    ang = math.radians(10)
    assert plane_iou_2d(a.corners(), wall(0, 0, 4 * math.cos(ang), 4 * math.sin(ang)).corners()) == 0.0
    ang = math.radians(3)
    assert plane_iou_2d(a.corners(), wall(0, 0, 4 * math.cos(ang), 4 * math.sin(ang)).corners()) > 0.9


def test_parallel_far_apart_and_signed_distance_quirk():
    pred = wall(0, 0, 4, 0).corners()  # normal (b - a) x up points to -y
    behind = wall(0, -0.3, 4, -0.3).corners()  # +0.3 m along the normal
    ahead = wall(0, 0.3, 4, 0.3).corners()  # -0.3 m along the normal
    far_ahead = wall(0, 5.0, 4, 5.0).corners()
    assert plane_iou_2d(pred, behind) == 0.0
    assert plane_iou_2d(pred, behind, corrected_distance=True) == 0.0
    # official: signed distance -0.3 < 0.2 passes, projection ignores the offset -> IoU 1
    assert plane_iou_2d(pred, ahead) == pytest.approx(1.0)
    assert plane_iou_2d(pred, far_ahead) == pytest.approx(1.0)
    assert plane_iou_2d(pred, ahead, corrected_distance=True) == 0.0
    assert plane_iou_2d(pred, wall(0, 0.1, 4, 0.1).corners(), corrected_distance=True) == pytest.approx(1.0)
    assert planes_parallel_and_close(pred, ahead) and not planes_parallel_and_close(pred, ahead, corrected_distance=True)


def test_openings_on_same_wall():
    w = wall(0, 0, 4, 0, h=2.5)
    d1 = Door(0, 0, 1.0, 0.0, 1.0, 1.0, 2.0)  # x [0.5, 1.5], z [0, 2]
    d2 = Door(1, 0, 1.5, 0.0, 1.0, 1.0, 2.0)  # x [1.0, 2.0]
    assert plane_iou_2d(d1.corners(w), d2.corners(w)) == pytest.approx(1.0 / 3.0)


def test_degenerate_plane_raises_and_matrix_reports():
    flat = wall(0, 0, 4, 0, h=0.0).corners()
    ok = wall(0, 0, 4, 0).corners()
    with pytest.raises(DegeneratePlaneError, match="zero-area"):
        plane_iou_2d(flat, ok)
    m, bad = plane_iou_matrix([ok, flat], [ok])
    assert m.dtype == np.float32 and m.shape == (2, 1)
    assert m[0, 0] == 1.0 and m[1, 0] == 0.0 and bad == [(1, 0)]


# ---- matching -------------------------------------------------------------------------------------
def test_hungarian_maximises_matches():
    iou = np.array([[0.9, 0.3], [0.3, 0.0]])
    m = match(iou, 0.25)
    assert m.tuple == EvalTuple(2, 2, 2)
    assert sorted(m.pairs) == [(0, 1), (1, 0)]
    assert match(iou, 0.5).tuple.tp == 1


def test_iou_at_threshold_counts_like_spatiallm():
    # cost stays 1e6 (IoU is not > 0.25) but the forced assignment is counted (IoU >= 0.25)
    assert match(np.array([[0.25]], dtype=np.float32), 0.25).tuple.tp == 1
    # a float32 IoU just below the threshold in float64 rounds onto it
    assert match(np.array([[0.2500000001]], dtype=np.float32), 0.25).tuple.tp == 1
    assert match(np.array([[0.2499]], dtype=np.float32), 0.25).tuple.tp == 0


def test_eval_tuple_f1_and_masking():
    assert EvalTuple(1, 1, 2).f1 == pytest.approx(2 / 3)
    assert EvalTuple(0, 0, 3).f1 == 0 and not EvalTuple(0, 0, 3).masked
    assert EvalTuple(0, 0, 0).masked
    assert masked_mean_f1([EvalTuple(1, 1, 1), EvalTuple(0, 0, 0), EvalTuple(0, 2, 0)]) == 0.5
    assert masked_mean_f1([EvalTuple(0, 0, 0)]) is None
    m = match(np.zeros((0, 3)), 0.25)
    assert m.tuple == EvalTuple(0, 0, 3) and m.gt_matched.shape == (3,)
    with pytest.raises(ValueError, match="2-D"):
        match(np.zeros(3), 0.25)
