"""Known answers at every threshold of the eval, for each element kind (walls, doors, windows, boxes).

One GT element and one prediction per scene, placed so that their IoU is known by hand: an offset ``d`` along
the element's length ``L`` (same height, same plane) gives IoU ``(L - d) / (L + d)``. At IoU 0.2 neither
threshold matches, at IoU 1/3 (between the thresholds) F1@0.25 = 1 and F1@0.5 = 0, at IoU 0.6 both match; in the
official protocol and in the corrected one (``corrected_distance`` and ``corrected_box_z``).
"""

from __future__ import annotations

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
