"""Label names / ids / instances -> the four RGBB groups, and precedence specs."""

import json

import numpy as np
import pytest

from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL
from spatiallm_rgbb.data.groups import (
    SPATIALLM_20_CATEGORIES,
    SPATIALLM_59_CATEGORIES,
    apply_precedence,
    build_label_map,
    ids_to_groups,
    labels_to_groups,
    load_label_map,
    names_to_groups,
    normalize_class_name,
    parse_precedence,
    precedence_rank,
)


def test_spatiallm_categories_are_furniture_out_of_the_box():
    assert len(SPATIALLM_59_CATEGORIES) == 59 and len(SPATIALLM_20_CATEGORIES) == 20
    g59 = names_to_groups(list(SPATIALLM_59_CATEGORIES))
    g20 = names_to_groups(list(SPATIALLM_20_CATEGORIES))
    assert (g59 == FURNITURE).all() and (g20 == FURNITURE).all()


def test_layout_and_background_names():
    names = ["wall", "door", "window", "floor", "ceiling", "other", "Dining_Table", "dining-table", " TV  cabinet "]
    assert names_to_groups(names).tolist() == [WALL, OPENING, OPENING, OTHER, OTHER, OTHER,
                                               FURNITURE, FURNITURE, FURNITURE]
    assert normalize_class_name("Floor-Standing_Lamp") == "floor standing lamp"


def test_unknown_names_listed_with_counts_and_first_row():
    with pytest.raises(ValueError) as e:
        names_to_groups(["sofa", "blob", "wall", "blob", "zork"], where="scene_labels.npy")
    msg = str(e.value)
    assert "scene_labels.npy" in msg
    assert "'blob' (2 points, first at row 1)" in msg
    assert "'zork' (1 points, first at row 4)" in msg
    assert "2 unknown class names (3 of 5 points)" in msg


def test_user_map_overrides_and_resolves_class_names():
    lm = build_label_map({"carpet": "other", "lamp": "sofa", "glass door": 3})
    assert lm["carpet"] == OTHER and lm["lamp"] == FURNITURE and lm["glass door"] == OPENING
    assert names_to_groups(["carpet", "lamp", "glass_door"], {"carpet": "other", "lamp": "sofa",
                                                              "glass door": 3}).tolist() == [0, 1, 3]
    with pytest.raises(ValueError, match="neither a group name"):
        build_label_map({"lamp": "not-a-class"})


def test_integer_labels_need_a_map():
    ids = np.array([0, 5, 5, 7, -1])
    got = labels_to_groups(ids, {"0": "floor", "5": "wall", "7": "bed", "-1": "other"})
    assert got.tolist() == [OTHER, WALL, WALL, FURNITURE, OTHER]
    with pytest.raises(ValueError, match="need a map"):
        labels_to_groups(ids)
    with pytest.raises(ValueError, match=r"unknown class ids .*7 \(1 points, first at row 3\)"):
        ids_to_groups(ids, {0: "other", 5: "wall", -1: "other"})
    assert labels_to_groups(np.array([0, 1, 2, 3]), "groups").tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="group ids"):
        labels_to_groups(np.array([0, 4]), "groups")


def test_instance_ids():
    inst = np.array([10, 10, 11, 12, 0])
    got = ids_to_groups(inst, {10: "chair", 11: "door", 12: "wall", 0: "other"}, kind="instance ids")
    assert got.tolist() == [FURNITURE, FURNITURE, OPENING, WALL, OTHER]


def test_length_mismatch_and_shape():
    with pytest.raises(ValueError, match="3 labels for 4 points"):
        labels_to_groups(["wall", "door", "sofa"], num_points=4)
    with pytest.raises(ValueError, match="shape"):
        labels_to_groups(np.zeros((2, 2), dtype=int), "groups")


def test_load_label_map(tmp_path):
    p = tmp_path / "map.json"
    p.write_text(json.dumps({"1": "wall", "2": "door"}))
    assert labels_to_groups(np.array([1, 2]), load_label_map(p)).tolist() == [WALL, OPENING]
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_label_map(bad)


def test_precedence():
    assert parse_precedence(None) == (OPENING, FURNITURE, WALL)
    assert parse_precedence("wall > opening > furniture") == (WALL, OPENING, FURNITURE)
    assert precedence_rank("wall,furniture,opening").tolist() == [0, 2, 3, 1]
    with pytest.raises(ValueError, match="once each"):
        parse_precedence("wall,wall,opening")
    with pytest.raises(ValueError, match="group name"):
        parse_precedence("wall,door,furniture")
    claims = {WALL: np.array([1, 1, 0, 0], bool), FURNITURE: np.array([1, 0, 1, 0], bool),
              OPENING: np.array([1, 1, 1, 0], bool)}
    assert apply_precedence(claims, 4).tolist() == [OPENING, OPENING, OPENING, OTHER]
    assert apply_precedence(claims, 4, "wall,furniture,opening").tolist() == [WALL, WALL, FURNITURE, OTHER]
