"""Known answers at every threshold of the eval, for each element kind (walls, doors, windows, boxes).

One GT element and one prediction per scene, placed so that their IoU is known by hand: an offset ``d`` along
the element's length ``L`` (same height, same plane) gives IoU ``(L - d) / (L + d)``. At IoU 0.2 neither
threshold matches, at IoU 1/3 (between the thresholds) F1@0.25 = 1 and F1@0.5 = 0, at IoU 0.6 both match; in the
official protocol and in the corrected one (``corrected_distance`` and ``corrected_box_z``).
"""

from __future__ import annotations

import numpy as np
import pytest

from spatiallm_rgbb.eval import evaluate
from test_eval_metrics import write_set

ROOM = [  # 4 x 3 m room, 2.5 m high
    "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)",
    "wall_1=Wall(4.0,0.0,0.0,4.0,3.0,0.0,2.5,0.2)",
]


def _offset(length: float, iou: float) -> float:
    return length * (1 - iou) / (1 + iou)


def _lines(kind: str, iou: float):
    """(gt lines, pred lines) of one scene whose only pair of ``kind`` has the given IoU."""
    if kind == "wall":
        d = _offset(4.0, iou)
        return [ROOM[0]], [f"wall_0=Wall({d!r},0.0,0.0,{4.0 + d!r},0.0,0.0,2.5,0.2)"]
    if kind == "door":  # 0.9 m wide on wall_0 (along x)
        d = _offset(0.9, iou)
        return ROOM + ["door_0=Door(wall_0,1.0,0.0,1.0,0.9,2.0)"], ROOM + [f"door_0=Door(wall_0,{1.0 + d!r},0.0,1.0,0.9,2.0)"]
    if kind == "window":  # 1.2 m wide on wall_1 (along y)
        d = _offset(1.2, iou)
        return (ROOM + ["window_0=Window(wall_1,4.0,1.5,1.5,1.2,1.0)"],
                ROOM + [f"window_0=Window(wall_1,4.0,{1.5 + d!r},1.5,1.2,1.0)"])
    # a 2 x 1 x 1 m box standing on the floor, moved along its 2 m side
    d = _offset(2.0, iou)
    return ["bbox_0=Bbox(sofa,0.0,0.0,0.5,0.0,2.0,1.0,1.0)"], [f"bbox_0=Bbox(sofa,{d!r},0.0,0.5,0.0,2.0,1.0,1.0)"]


@pytest.mark.parametrize("corrected", [False, True], ids=["official", "corrected"])
@pytest.mark.parametrize("kind", ["wall", "door", "window", "box"])
@pytest.mark.parametrize("iou, f1_25, f1_50", [(0.2, 0.0, 0.0), (1 / 3, 1.0, 0.0), (0.6, 1.0, 1.0)])
def test_f1_at_each_threshold_for_a_pair_of_known_iou(tmp_path, kind, corrected, iou, f1_25, f1_50):
    gt, pred = _lines(kind, iou)
    res = evaluate(*write_set(tmp_path, {"a": gt}, {"a": pred}), verbose=False,
                   corrected_distance=corrected, corrected_box_z=corrected)
    name = "sofa" if kind == "box" else kind
    e = res["per_class"][name]
    assert (e["num_gt"], e["num_pred"]) == (1, 1)
    assert (e["f1@0.25"], e["f1@0.5"]) == (f1_25, f1_50)
    assert (e["tp@0.25"], e["tp@0.5"]) == (int(f1_25), int(f1_50))
    assert (e["miss@0.25"], e["miss@0.5"]) == (1 - f1_25, 1 - f1_50)
    mean = res["mean"]["boxes" if kind == "box" else "layout"]
    if kind in ("door", "window"):  # the walls the openings hang on match perfectly at both thresholds
        assert (res["per_class"]["wall"]["f1@0.25"], res["per_class"]["wall"]["f1@0.5"]) == (1.0, 1.0)
        other = "window" if kind == "door" else "door"
        assert res["per_class"][other]["f1@0.25"] is None  # masked: neither side has one
        assert (mean["f1@0.25"], mean["f1@0.5"]) == ((1 + f1_25) / 2, (1 + f1_50) / 2)
    else:
        assert (mean["f1@0.25"], mean["f1@0.5"]) == (f1_25, f1_50)


@pytest.mark.parametrize("kind", ["wall", "door", "window", "box"])
def test_one_of_two_gt_elements_matched_gives_f1_two_thirds(tmp_path, kind):
    """Two GT elements, one prediction at IoU 1/3 of the first: P = 1, R = 1/2 at 0.25; nothing at 0.5."""
    gt, pred = _lines(kind, 1 / 3)
    extra = {
        "wall": "wall_5=Wall(0.0,3.0,0.0,4.0,3.0,0.0,2.5,0.2)",
        "door": "door_5=Door(wall_1,4.0,2.0,1.0,0.9,2.0)",
        "window": "window_5=Window(wall_0,3.0,0.0,1.5,1.2,1.0)",
        "box": "bbox_5=Bbox(sofa,5.0,5.0,0.5,0.0,2.0,1.0,1.0)",
    }[kind]
    res = evaluate(*write_set(tmp_path, {"a": gt + [extra]}, {"a": pred}), verbose=False)
    e = res["per_class"]["sofa" if kind == "box" else kind]
    assert e["f1@0.25"] == pytest.approx(2 / 3) and e["f1@0.5"] == 0.0
    assert (e["miss@0.25"], e["miss@0.5"]) == (0.5, 1.0)


# ---- the plane test's distance threshold and the degenerate check, the box z intervals -------------------------
def _wall(y: float, height: float = 2.5):
    from spatiallm_rgbb.layout import Wall

    return Wall(0, 0.0, y, 0.0, 4.0, y, 0.0, height, 0.2).corners()


def test_a_parallel_wall_exactly_at_the_distance_tolerance_is_not_compared():
    from spatiallm_rgbb.eval.iou import DISTANCE_TOLERANCE, plane_iou_2d

    # wall a -> b along +x, normal (b - a) x (top - a) = (0, -4h, 0): a wall at y = -d lies at signed distance +d
    assert (0.2 * (4 * 2.5)) / (4 * 2.5) == DISTANCE_TOLERANCE == 0.2  # exactly at the threshold in floats
    assert plane_iou_2d(_wall(0.0), _wall(-0.2)) == 0.0  # "< 0.2" as SpatialLM: not compared
    assert plane_iou_2d(_wall(0.0), _wall(-0.19)) == 1.0
    assert plane_iou_2d(_wall(0.0), _wall(-0.2), corrected_distance=True) == 0.0


def test_a_degenerate_ground_truth_rectangle_is_reported_not_a_crash():
    from spatiallm_rgbb.eval.iou import DegeneratePlaneError, plane_iou_2d, plane_iou_matrix

    flat = _wall(0.0, height=0.0)  # zero area: normal length 0
    with pytest.raises(DegeneratePlaneError):
        plane_iou_2d(_wall(0.0), flat)
    tiny = _wall(0.0, height=2.5e-8)  # normal length 4 * 2.5e-8 = 1e-7
    with pytest.raises(DegeneratePlaneError):  # |n1| = 0.1, |n2| = 1e-7: the product 1e-8 is below 1e-6
        plane_iou_2d(_wall(0.0, height=0.025), tiny)
    iou, bad = plane_iou_matrix([_wall(0.0)], [_wall(0.0), flat])
    assert iou.tolist() == [[1.0, 0.0]] and bad == [(0, 1)]


@pytest.mark.parametrize("corrected, expected", [(False, 0.5), (True, 0.5)])
def test_box_z_overlap_with_the_lower_box_first_and_second(corrected, expected):
    """Unit footprints; a spans z [0, 1] (centre 0.5), b spans [0, 2] (centre 1): true overlap 1, IoU 1 / (1 + 2 - 1).
    Official (bbox 0.9.4, intervals [cz - h, cz]): [-0.5, 0.5] and [-1, 1]: overlap 1 as well."""
    from spatiallm_rgbb.eval.iou import box_iou_3d
    from spatiallm_rgbb.layout import Bbox

    a = Bbox(0, "x", 0.0, 0.0, 0.5, 0.0, 1.0, 1.0, 1.0)
    b = Bbox(0, "x", 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 2.0)
    assert box_iou_3d(a, b, corrected_z=corrected) == expected
    assert box_iou_3d(b, a, corrected_z=corrected) == expected
    # b raised by 1.5: true z [1.5, 3.5] overlaps a's [0, 1] not at all; the official intervals [-0.5, 0.5] and
    # [0.5, 2.5] touch: 0 either way; raised by 0.5: true [0.5, 2.5] -> overlap 0.5, IoU 0.5 / 2.5; official
    # [-0.5, 0.5] and [-0.5, 1.5] -> overlap 1, IoU 1 / 2
    up = Bbox(0, "x", 0.0, 0.0, 1.5, 0.0, 1.0, 1.0, 2.0)
    assert box_iou_3d(a, up, corrected_z=corrected) == (0.2 if corrected else 0.5)
    assert box_iou_3d(up, a, corrected_z=corrected) == (0.2 if corrected else 0.5)


def test_match_reports_which_elements_are_in_counted_pairs_at_each_threshold():
    from spatiallm_rgbb.eval.matching import match

    iou = np.array([[0.0, 0.6, 0.0], [0.3, 0.0, 0.0]], dtype=np.float32)  # 2 predictions, 3 GT
    m = match(iou, 0.25)
    assert m.tuple.tp == 2 and sorted(m.pairs) == [(0, 1), (1, 0)]
    assert m.pred_matched.tolist() == [True, True] and m.gt_matched.tolist() == [True, True, False]
    m = match(iou, 0.5)
    assert m.tuple.tp == 1 and m.pairs == [(0, 1)]
    assert m.pred_matched.tolist() == [True, False] and m.gt_matched.tolist() == [False, True, False]
    empty = match(np.zeros((0, 2), dtype=np.float32), 0.25)
    assert empty.gt_matched.tolist() == [False, False] and empty.tuple.num_gt == 2


def test_match_prefers_pairs_strictly_above_the_threshold_like_spatiallm():
    """SpatialLM's cost is -1 only where IoU > t (strictly), then it counts assigned pairs with IoU >= t. Here the
    solver takes the one strict pair (0, 1) and leaves (1, 0) at IoU 0, so the two pairs exactly at t (0, 0) and
    (1, 1) are never both counted: tp = 1, not 2."""
    from spatiallm_rgbb.eval.matching import match

    iou = np.array([[0.5, 0.6], [0.0, 0.5]], dtype=np.float32)
    assert match(iou, 0.5).tuple.tp == 1
    assert match(iou, 0.45).tuple.tp == 2  # all three pairs strictly above: the two-pair assignment wins


def test_match_compares_an_integer_matrix_as_floats():
    from spatiallm_rgbb.eval.matching import match

    assert match(np.array([[0]]), 0.5).tuple.tp == 0  # 0 < 0.5 (an integer threshold would round 0.5 to 0)
    assert match(np.array([[1]]), 0.5).tuple.tp == 1


@pytest.mark.parametrize("end", ["0.0,1e-06", "1e-06,0.0", "0.0,2e-06"])
def test_a_wall_whose_xy_extent_is_at_most_1e_6_m_is_left_out(tmp_path, end):
    """SpatialLM drops walls with an xy extent <= 1e-6 m (strictly above counts); its doors go with it."""
    gt = ["wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)", f"wall_1=Wall(0.0,0.0,0.0,{end},0.0,2.5,0.2)"]
    res = evaluate(*write_set(tmp_path, {"a": gt}, {"a": gt[:1]}), verbose=False)
    left_out = res["excluded_layout"]["gt"].get("zero_length_walls", 0)
    assert left_out == (0 if end == "0.0,2e-06" else 1)
    assert res["per_class"]["wall"]["num_gt"] == 2 - left_out


def test_boxes_raised_to_the_minimum_scale_are_counted_per_side(tmp_path):
    """A box counts as raised when its smallest scale is below 0.1 m; exactly 0.1 m is not raised."""
    gt = ["bbox_0=Bbox(lamp,1.0,1.0,1.0,0.0,0.1,0.5,0.05)", "bbox_1=Bbox(lamp,3.0,1.0,1.0,0.0,0.1,0.5,0.5)",
          "bbox_2=Bbox(lamp,5.0,1.0,1.0,0.0,0.05,0.05,0.05)"]
    pred = gt[1:2]
    res = evaluate(*write_set(tmp_path, {"a": gt}, {"a": pred}), verbose=False)
    assert res["raised_to_minimum_scale"] == {"pred": 0, "gt": 2}
    assert res["settings"]["label_mapping"] is False and res["settings"]["minimum_scale"] == 0.1


def test_counts_add_up_over_scenes(tmp_path):
    """num_gt, num_pred and tp are sums over the scenes; F1 is the mean of the per-scene F1."""
    scenes = {"a": ROOM, "b": ROOM[:1]}
    preds = {"a": ROOM[:1], "b": ROOM[:1] + ["wall_7=Wall(0.0,3.0,0.0,4.0,3.0,0.0,2.5,0.2)"]}
    e = evaluate(*write_set(tmp_path, scenes, preds), verbose=False)["per_class"]["wall"]
    assert (e["num_gt"], e["num_pred"], e["tp@0.25"]) == (3, 3, 2)
    assert e["f1@0.25"] == pytest.approx((2 / 3 + 2 / 3) / 2) and e["miss@0.25"] == pytest.approx(1 / 3)
