"""End-to-end tests of evaluate() on small GT/prediction folders with known answers."""

import json
import math

import pytest

from spatiallm_rgbb.eval import evaluate

ROOM = [  # 4 x 3 m room, 2.5 m high
    "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)",
    "wall_1=Wall(4.0,0.0,0.0,4.0,3.0,0.0,2.5,0.2)",
    "wall_2=Wall(4.0,3.0,0.0,0.0,3.0,0.0,2.5,0.2)",
    "wall_3=Wall(0.0,3.0,0.0,0.0,0.0,0.0,2.5,0.2)",
]
DOOR = "door_0=Door(wall_0,1.0,0.0,1.0,0.9,2.0)"
WINDOW = "window_0=Window(wall_1,4.0,1.5,1.5,1.2,1.0)"
SOFA = "bbox_0=Bbox(sofa,2.0,1.5,0.4,0.0,2.0,0.9,0.8)"
CHAIR = "bbox_1=Bbox(dining_chair,3.0,2.0,0.45,0.0,0.5,0.5,0.9)"


def write_set(root, scenes, preds, extra_columns=None):
    """scenes/preds: {id: [lines]} (a pred id absent from preds gets no file)."""
    gt_dir, pred_dir = root / "gt", root / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    for sid, lines in scenes.items():
        (gt_dir / f"{sid}.txt").write_text("\n".join(lines))
    for sid, lines in preds.items():
        (pred_dir / f"{sid}.txt").write_text("\n".join(lines))
    cols = ["id", "pcd", "layout"] + list(extra_columns or {})
    rows = [",".join(cols)]
    for sid in scenes:
        rows.append(",".join([sid, f"pcd/{sid}.ply", f"layout/{sid}.txt"] + [str(v[sid]) for v in (extra_columns or {}).values()]))
    (root / "test.csv").write_text("\n".join(rows) + "\n")
    return str(root / "test.csv"), str(gt_dir), str(pred_dir)


def run(paths, **kw):
    kw.setdefault("verbose", False)
    return evaluate(*paths, **kw)


def test_perfect_predictions_f1_one(tmp_path):
    scene = ROOM + [DOOR, WINDOW, SOFA, CHAIR]
    res = run(write_set(tmp_path, {"a": scene, "b": ROOM[:2]}, {"a": scene, "b": ROOM[:2]}))
    for name in ("wall", "door", "window", "sofa", "dining chair"):
        e = res["per_class"][name]
        assert (e["f1@0.25"], e["f1@0.5"], e["miss@0.25"]) == (1.0, 1.0, 0.0), name
    assert res["per_class"]["door"]["num_scenes"] == 1  # scene b masked for doors
    assert res["per_class"]["wall"]["num_gt"] == 6
    assert res["mean"]["layout"]["f1@0.25"] == 1.0 and res["mean"]["boxes"]["f1@0.25"] == 1.0
    assert res["box_classes"] == ["dining chair", "sofa"]  # no mapping: GT classes, "_" -> " "
    assert res["missing_predictions"] == [] and res["parse_warnings"] == []
    json.dumps(res)  # JSON-serialisable


def test_one_of_two_walls_missed(tmp_path):
    res = run(write_set(tmp_path, {"a": ROOM[:2]}, {"a": ROOM[:1]}))
    e = res["per_class"]["wall"]
    assert e["f1@0.25"] == pytest.approx(2 / 3) and e["miss@0.25"] == 0.5
    assert (e["tp@0.25"], e["num_gt"], e["num_pred"]) == (1, 2, 1)


def test_empty_both_scenes_masked_and_empty_pred_scores_zero(tmp_path):
    scenes = {"a": ROOM[:1], "b": [SOFA], "c": ROOM[:1]}
    preds = {"a": ROOM[:1], "b": [SOFA], "c": []}
    res = run(write_set(tmp_path, scenes, preds))
    wall = res["per_class"]["wall"]
    assert wall["num_scenes"] == 2 and wall["f1@0.25"] == 0.5  # (1 + 0) / 2, scene b masked
    assert wall["miss@0.25"] == 0.5
    assert res["per_class"]["door"]["f1@0.25"] is None  # masked everywhere
    assert res["mean"]["layout"]["num_classes_f1@0.25"] == 1


def test_missing_prediction_file_is_empty_and_reported(tmp_path, capsys):
    res = evaluate(*write_set(tmp_path, {"a": ROOM[:2], "b": ROOM[:2]}, {"a": ROOM[:2]}))
    assert res["missing_predictions"] == ["b"]
    assert res["per_class"]["wall"]["f1@0.25"] == 0.5 and res["per_class"]["wall"]["num_pred"] == 2
    out = capsys.readouterr().out
    assert "missing prediction files for 1 scene(s)" in out and "['b']" in out
    assert "F1 @.25 IoU" in out and "F1 @.50 IoU" in out and "Layouts" in out and "Objects" in out


def test_missing_gt_and_bad_metadata_are_clear_errors(tmp_path):
    paths = write_set(tmp_path, {"a": ROOM}, {"a": ROOM})
    (tmp_path / "gt" / "a.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"ground-truth.*\['a'\]"):
        run(paths)
    (tmp_path / "bad.csv").write_text("scene,pcd\nx,y\n")
    with pytest.raises(ValueError, match="'id' column"):
        run((str(tmp_path / "bad.csv"), paths[1], paths[2]))


def test_malformed_lines_skipped_and_reported_with_file_and_line(tmp_path):
    pred = ROOM[:2] + ["wall_9=Wall(1,2,3)", "bbox_5=Bbox(sofa,2.0,1.5"]
    res = run(write_set(tmp_path, {"a": ROOM[:2]}, {"a": pred}))
    warns = res["parse_warnings"]
    assert [(w["line_number"], w["file"].endswith("pred/a.txt")) for w in warns] == [(3, True), (4, True)]
    assert res["per_class"]["wall"]["f1@0.25"] == 1.0  # the bad line did not become a wall


def test_label_mapping_unknown_and_not_evaluated_classes(tmp_path):
    mapping = tmp_path / "map.tsv"
    mapping.write_text("spatiallm59\tspatiallm20\nsofa\tsofa\ndining chair\tchair\npillow\t\nmirror\tmirror\n")
    gt = [SOFA, CHAIR, "bbox_2=Bbox(pillow,1,1,0.5,0,0.4,0.4,0.2)", "bbox_3=Bbox(mirror,1,1,1.5,0,0.8,0.1,1.0)"]
    pred = [SOFA, CHAIR, "bbox_4=Bbox(spaceship,1,1,1,0,1,1,1)"]
    res = run(write_set(tmp_path, {"a": gt}, {"a": pred}), label_mapping=str(mapping))
    assert len(res["box_classes"]) == 20 and "chair" in res["box_classes"]
    assert res["settings"]["label_mapping"] is True
    assert res["per_class"]["chair"]["f1@0.25"] == 1.0 and res["per_class"]["sofa"]["f1@0.25"] == 1.0
    unknown = res["unknown_classes"]
    assert unknown["unmapped"] == {"gt": {"pillow": 1}, "pred": {"spaceship": 1}}
    assert unknown["not_evaluated"]["gt"] == {"mirror": 1}
    other = tmp_path / "other"
    other.mkdir()
    with pytest.raises(ValueError, match="no column 'nope'"):
        run(write_set(other, {"a": gt}, {"a": pred}), label_mapping=str(mapping), label_to="nope")


def test_zero_length_wall_and_its_door_left_out_and_reported(tmp_path):
    gt = ROOM[:1] + [DOOR]
    pred = ROOM[:1] + ["wall_1=Wall(2.0,2.0,0.0,2.0,2.0,0.0,2.5,0.2)", "door_0=Door(wall_1,2.0,2.0,1.0,0.9,2.0)"]
    res = run(write_set(tmp_path, {"a": gt}, {"a": pred}))
    assert res["per_class"]["wall"]["num_pred"] == 1 and res["per_class"]["wall"]["f1@0.25"] == 1.0
    assert res["per_class"]["door"]["num_pred"] == 0 and res["per_class"]["door"]["f1@0.25"] == 0.0
    assert res["excluded_layout"]["pred"] == {"doors_on_missing_or_zero_length_walls": 1, "zero_length_walls": 1}


def test_zero_height_wall_reported_not_crashing_and_still_counted(tmp_path, capsys):
    pred = ROOM[:1] + ["wall_1=Wall(4.0,0.0,0.0,4.0,3.0,0.0,0.0,0.2)"]
    res = evaluate(*write_set(tmp_path, {"a": ROOM[:2]}, {"a": pred}))
    assert res["per_class"]["wall"]["num_pred"] == 2  # denominator unchanged
    assert res["per_class"]["wall"]["f1@0.25"] == 0.5
    assert res["degenerate_planes"] == [{"scene": "a", "class": "wall", "pairs": 2, "pred_ids": [1], "gt_ids": [0, 1]}]
    assert "AssertionError" in capsys.readouterr().out


def test_corrected_distance_flag(tmp_path):
    # GT wall 1 m in front of the predicted wall's plane (negative side of its normal)
    gt = ["wall_0=Wall(0.0,1.0,0.0,4.0,1.0,0.0,2.5,0.2)"]
    pred = ["wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)"]
    paths = write_set(tmp_path, {"a": gt}, {"a": pred})
    assert run(paths)["per_class"]["wall"]["f1@0.25"] == 1.0  # official signed test
    corrected = run(paths, corrected_distance=True)
    assert corrected["per_class"]["wall"]["f1@0.25"] == 0.0
    assert corrected["settings"]["corrected_distance"] is True


def test_box_min_scale_and_extra_thresholds(tmp_path):
    gt = ["bbox_0=Bbox(lamp,1.0,1.0,1.0,0.0,0.0,0.0,0.0)"]
    pred = ["bbox_0=Bbox(lamp,1.0,1.0,1.0,0.0,0.05,0.0,0.0)"]
    res = run(write_set(tmp_path, {"a": gt}, {"a": pred}), thresholds=(0.25, 0.5, 0.9))
    assert res["per_class"]["lamp"]["f1@0.9"] == 1.0  # both raised to a 0.1 m cube
    assert res["raised_to_minimum_scale"] == {"pred": 1, "gt": 1}


def test_half_matching_boxes_threshold_split(tmp_path):
    gt = ["bbox_0=Bbox(sofa,0.0,0.0,0.5,0.0,2.0,1.0,1.0)"]
    pred = ["bbox_0=Bbox(sofa,0.7,0.0,0.5,0.0,2.0,1.0,1.0)"]  # overlap 1.3 / union 2.7 = 0.48148
    res = run(write_set(tmp_path, {"a": gt}, {"a": pred}))
    e = res["per_class"]["sofa"]
    assert (e["f1@0.25"], e["f1@0.5"], e["miss@0.25"], e["miss@0.5"]) == (1.0, 0.0, 0.0, 1.0)
    assert math.isclose(res["mean"]["boxes"]["f1@0.5"], 0.0)


def test_box_classes_argument_normalised_without_mapping(tmp_path):
    res = run(write_set(tmp_path, {"a": [SOFA, CHAIR]}, {"a": [CHAIR]}), box_classes=["dining_chair"])
    assert res["box_classes"] == ["dining chair"]
    assert res["per_class"]["dining chair"]["f1@0.25"] == 1.0
    assert res["unknown_classes"]["not_evaluated"]["gt"] == {"sofa": 1}
