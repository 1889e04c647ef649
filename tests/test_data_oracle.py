"""Oracle groups from a metric layout: boxes (rotated), doors/windows in walls, walls, precedence."""

import math

import numpy as np
import pytest

from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL
from spatiallm_rgbb.data.oracle import box_mask, oracle_from_text, oracle_labels
from spatiallm_rgbb.data.tiny_scene import tiny_room
from spatiallm_rgbb.layout import Layout

ROOM = """wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)
door_0=Door(wall_0,1.0,0.0,1.0,0.8,2.0)
bbox_0=Bbox(sofa,2.0,2.0,0.5,0.0,1.0,0.5,1.0)
"""


def test_box_of_known_points():
    lay = Layout.from_text("bbox_0=Bbox(sofa,2.0,2.0,0.5,0.0,1.0,0.5,1.0)")
    pts = np.array([
        [2.0, 2.0, 0.5],    # centre
        [2.49, 2.24, 0.99],  # inside, near a corner
        [2.52, 2.0, 0.5],   # just outside in x, within the default box margin (3 cm)
        [2.0, 2.28, 0.5],   # just outside in y, within the margin
        [2.0, 2.0, 1.04],   # above, past the margin
        [2.0, 2.0, -0.04],  # below, past the margin
        [2.54, 2.0, 0.5],   # outside in x, past the margin
    ])
    assert oracle_labels(pts, lay).groups.tolist() == [FURNITURE, FURNITURE, FURNITURE, FURNITURE, OTHER, OTHER, OTHER]
    assert oracle_labels(pts, lay, box_margin=0.0).groups.tolist() == [FURNITURE, FURNITURE] + [OTHER] * 5
    assert oracle_labels(pts, lay, box_margin=0.05).groups.tolist() == [FURNITURE] * 7


def test_rotated_box_honours_angle():
    ang = math.pi / 4
    lay = Layout.from_text(f"bbox_0=Bbox(bed,0.0,0.0,0.5,{ang},2.0,0.2,1.0)")
    c, s = math.cos(ang), math.sin(ang)
    on_axis = np.array([[0.9 * c, 0.9 * s, 0.5]])  # along the rotated long axis: inside
    off_axis = np.array([[0.9, 0.0, 0.5]])  # inside the unrotated box, outside the rotated one
    pts = np.concatenate([on_axis, off_axis])
    assert oracle_labels(pts, lay).groups.tolist() == [FURNITURE, OTHER]
    assert box_mask(off_axis, (0, 0, 0.5), (2.0, 0.2, 1.0), 0.0).tolist() == [True]


def test_door_in_known_wall():
    lay = Layout.from_text(ROOM)
    pts = np.array([
        [1.0, 0.0, 1.0],    # door centre
        [1.39, 0.09, 0.05],  # door, bottom corner, inside the wall's half thickness (0.1)
        [1.0, 0.14, 1.9],   # door, within half thickness + margin (0.1 + 0.05)
        [1.0, 0.16, 1.0],   # beyond the plane tolerance: other
        [1.45, 0.1, 1.0],   # beside the door on the wall's face, past the opening margin: wall
        [1.0, 0.0, 2.1],    # above the door, still on the wall: wall
        [1.0, 0.0, 2.6],    # above the wall's height: other
        [4.14, 0.0, 1.0],   # past the wall's end but within its end cap (0.1) + margin (0.05): wall
        [4.16, 0.0, 1.0],   # past the margin: other
        [2.0, 2.0, 0.5],    # in the sofa box
    ])
    res = oracle_labels(pts, lay)
    assert res.groups.tolist() == [OPENING, OPENING, OPENING, OTHER, WALL, WALL, OTHER, WALL, OTHER, FURNITURE]
    # entity ids index layout.entities(): wall_0, door_0, bbox_0
    assert res.entity.tolist() == [1, 1, 1, -1, 0, 0, -1, 0, -1, 2]


def test_precedence_is_configurable():
    text = "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)\nbbox_0=Bbox(bookcase,1.0,0.05,1.0,0.0,1.0,0.3,2.0)\n"
    lay = Layout.from_text(text)
    pt = np.array([[1.0, 0.1, 1.0]])  # on the wall's face and in the bookcase
    assert oracle_labels(pt, lay).groups.tolist() == [FURNITURE]
    assert oracle_labels(pt, lay, precedence="wall,opening,furniture").groups.tolist() == [WALL]
    res = oracle_labels(pt, lay)
    assert res.claims[WALL].tolist() == [True] and res.claims[FURNITURE].tolist() == [True]


def test_zero_thickness_wall_uses_min_tol():
    lay = Layout.from_text("wall_0=Wall(0.0,0.0,0.0,2.0,0.0,0.0,2.0,0.0)")
    pts = np.array([[1.0, 0.069, 1.0], [1.0, 0.071, 1.0]])  # min_tol 0.02 + margin 0.05
    assert oracle_labels(pts, lay).groups.tolist() == [WALL, OTHER]
    assert oracle_labels(pts, lay, margin=0.0, min_tol=0.08).groups.tolist() == [WALL, WALL]


def test_box_label_map():
    lay = Layout.from_text("bbox_0=Bbox(carpet,0,0,0.01,0,2,2,0.02)\nbbox_1=Bbox(lamp,3,0,1,0,0.5,0.5,2)")
    pts = np.array([[0.0, 0.0, 0.01], [3.0, 0.0, 1.0]])
    assert oracle_labels(pts, lay).groups.tolist() == [FURNITURE, FURNITURE]
    assert oracle_labels(pts, lay, box_label_map={"carpet": "other", "lamp": "furniture"}).groups.tolist() == [
        OTHER, FURNITURE]
    with pytest.raises(ValueError, match="lamp"):
        oracle_labels(pts, lay, box_label_map={"carpet": "other"})


def test_unparsable_line_warns_with_line_number():
    text = ROOM + "bbox_1=Bbox(chair,1.0,oops)\n"
    with pytest.warns(UserWarning, match=r"scene.txt:4"):
        res = oracle_from_text(np.array([[2.0, 2.0, 0.5]]), text, source="scene.txt")
    assert res.groups.tolist() == [FURNITURE]
    assert any(w.startswith("scene.txt:4:") for w in res.warnings)


def test_discretized_layout_is_refused_or_undiscretized():
    metric = Layout.from_text(ROOM)
    binned = metric.copy()
    for e in binned.entities():
        e.discretize(1280)
    with pytest.raises(ValueError, match="discretized"):
        oracle_labels(np.array([[1.0, 0.0, 1.0]]), binned)
    res = oracle_from_text(np.array([[1.0, 0.0, 1.0], [2.0, 2.0, 0.5]]), binned.to_text(), discretized_num_bins=1280)
    assert res.groups.tolist() == [OPENING, FURNITURE]


def test_bad_points():
    lay = Layout.from_text(ROOM)
    with pytest.raises(ValueError, match="empty"):
        oracle_labels(np.zeros((0, 3)), lay)
    with pytest.raises(ValueError, match=r"1 of 2 points have non-finite coordinates \(first at row 1\)"):
        oracle_labels(np.array([[0, 0, 0], [np.nan, 0, 0]]), lay)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        oracle_labels(np.zeros((3, 2)), lay)


def test_tiny_room_has_every_group():
    s = tiny_room(step=0.08)
    g = oracle_from_text(s.points, s.layout_text).groups
    counts = np.bincount(g, minlength=4)
    assert (counts > 0).all()
    # the window pane lies in wall_1's inner face at x = 3.95, y in 0.9..2.1, z in 1.0..2.0
    pane = (np.abs(s.points[:, 0] - 3.95) < 0.02) & (np.abs(s.points[:, 1] - 1.5) < 0.5) & \
        (np.abs(s.points[:, 2] - 1.5) < 0.4)
    assert pane.sum() > 10 and (g[pane] == OPENING).all()


def test_noise_shell_and_floor_rules():
    """A point pushed just outside a box by noise is furniture, unless it is on a wall's face; the floor is other."""
    text = ("wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)\n"
            "door_0=Door(wall_0,1.0,0.0,1.0,0.8,2.0)\n"
            "bbox_0=Bbox(table,2.5,1.0,0.4,0.0,1.0,1.0,0.8)\n")
    lay = Layout.from_text(text)
    pts = np.array([
        [3.02, 1.0, 0.5],   # 2 cm outside the table's side: furniture (box margin)
        [2.5, 1.0, 0.005],  # the floor under the table, between its legs: other (floor band)
        [1.0, 0.0, 0.01],   # the floor at the door's threshold: other
        [1.41, 0.0, 1.0],   # inside the wall's solid 1 cm beside the door (a jamb point): opening
        [1.42, 0.1, 1.0],   # on the wall's face 2 cm beside the door: wall
        [2.0, 0.0, 2.52],   # 2 cm above the wall's top: wall (z_margin)
        [2.0, 0.14, 0.01],  # floor 4 cm in front of the wall's face: other
    ])
    assert oracle_labels(pts, lay).groups.tolist() == [FURNITURE, OTHER, OTHER, OPENING, WALL, WALL, OTHER]
    no_floor = oracle_labels(pts, lay, floor_band=0.0).groups.tolist()
    assert no_floor[1] == FURNITURE and no_floor[2] == OPENING
    with pytest.raises(ValueError, match="box_margin"):
        oracle_labels(pts, lay, box_margin=-0.01)
    with pytest.raises(ValueError, match="floor_band"):
        oracle_labels(pts, lay, floor_band=float("nan"))


def test_agreement_with_synth_labels_on_a_noisy_scene():
    """The oracle recovers the generator's own labels on a default noisy scene (the README's numbers)."""
    from spatiallm_rgbb.synth import generate_scene

    sc = generate_scene(3)
    g = oracle_labels(sc.points, sc.layout).groups
    assert (g == sc.groups).mean() >= 0.97
    for k in (FURNITURE, WALL, OPENING, OTHER):
        assert (g[sc.groups == k] == k).mean() >= 0.93, k
