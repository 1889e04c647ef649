"""Tests of the procedural scene generator (spatiallm_rgbb.synth): determinism, label/layout agreement,
class-blind colours, room shapes, clutter, thin openings, density knobs and the written dataset."""

from __future__ import annotations

import csv
import math
import subprocess
import sys

import numpy as np
import pytest
from shapely.geometry import LineString, Polygon
from shapely.ops import polygonize, unary_union

from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL
from spatiallm_rgbb.layout import SPATIALLM_EVAL_20, Layout
from spatiallm_rgbb.synth import (
    FURNITURE_CLASSES,
    SceneConfig,
    assign_splits,
    generate_scene,
    instance_table,
    label_violations,
    read_scene,
    scene_seeds,
    write_dataset,
)

TINY = SceneConfig.tiny()
TINY_EXACT = TINY.replace(noise_std=0.0)
SEEDS = range(12)


@pytest.fixture(scope="module")
def tiny_scenes():
    return [generate_scene(s, TINY) for s in range(80)]


def _footprint(layout: Layout) -> list[Polygon]:
    """Rooms of a layout: the faces of the planar graph of its wall centre lines."""
    lines = [LineString([(w.ax, w.ay), (w.bx, w.by)]) for w in layout.walls]
    return list(polygonize(unary_union(lines)))


def _box_poly(b) -> Polygon:
    return Polygon(b.footprint())


# -- determinism ---------------------------------------------------------------------------------
def test_same_seed_bit_identical_and_seeds_differ():
    a, b = generate_scene(7, TINY), generate_scene(7, TINY)
    assert a.points.dtype == np.float32 and a.colors.dtype == np.uint8
    assert a.groups.dtype == np.int64 and a.instances.dtype == np.int64
    assert a.points.tobytes() == b.points.tobytes()
    assert a.colors.tobytes() == b.colors.tobytes()
    assert np.array_equal(a.groups, b.groups) and np.array_equal(a.instances, b.instances)
    assert a.layout_text() == b.layout_text()
    c = generate_scene(8, TINY)
    assert c.layout_text() != a.layout_text()


def test_sampling_knobs_keep_the_layout():
    base = generate_scene(3, TINY)
    dense = generate_scene(3, TINY.replace(points_per_m2=2 * TINY.points_per_m2, noise_std=0.0))
    assert dense.layout_text() == base.layout_text()
    ratio = dense.num_points / base.num_points
    assert 1.6 < ratio < 2.4, ratio


def test_low_support_factor_thins_the_cloud():
    full = generate_scene(5, TINY.replace(low_support_prob=0.0))
    low = generate_scene(5, TINY.replace(low_support_prob=1.0, low_support_factor=(0.25, 0.25)))
    assert low.layout_text() == full.layout_text()
    assert low.stats["low_support"] and low.stats["density_factor"] == 0.25
    assert 0.15 < low.num_points / full.num_points < 0.4


def test_scene_sizes():
    tiny = [generate_scene(s, TINY).num_points for s in range(20)]
    assert 2500 <= np.median(tiny) <= 5500, tiny
    default = [generate_scene(s).num_points for s in range(8)]
    assert 20000 <= np.median(default) <= 60000, default


# -- labels agree with the layout ----------------------------------------------------------------
@pytest.mark.parametrize("seed", list(SEEDS))
def test_labels_match_layout_exactly_without_noise(seed):
    scene = generate_scene(seed, TINY_EXACT)
    parsed = Layout.from_text(scene.layout_text())  # the written ground truth, not the in-memory one
    v = label_violations(scene.points, scene.groups, scene.instances, parsed, tol=1e-4)
    assert v == {k: 0 for k in v}, v


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_labels_match_layout_default_scene_with_noise(seed):
    scene = generate_scene(seed)
    sigma = SceneConfig().noise_std
    v = label_violations(scene.points, scene.groups, scene.instances, scene.layout, tol=6 * sigma)
    assert v == {k: 0 for k in v}, v


def test_label_check_detects_wrong_labels():
    scene = generate_scene(2, TINY_EXACT)
    assert not any(label_violations(scene.points, scene.groups, scene.instances, scene.layout, tol=1e-4).values())
    furn = np.flatnonzero(scene.groups == FURNITURE)[:30]
    g, inst = scene.groups.copy(), scene.instances.copy()
    g[furn], inst[furn] = WALL, 0  # furniture points claimed by wall_0
    v = label_violations(scene.points, g, inst, scene.layout, tol=1e-4)
    assert v["wall_outside_wall"] > 0
    pts = scene.points.copy()
    box_pts = np.flatnonzero(scene.groups == FURNITURE)[:10]
    pts[box_pts, 2] += 5.0  # lifted out of their boxes
    assert label_violations(pts, scene.groups, scene.instances, scene.layout, tol=1e-4)["furniture_outside_box"] == 10
    g2 = scene.groups.copy()
    g2[np.flatnonzero(scene.groups == OPENING)[:5]] = OTHER
    assert label_violations(scene.points, g2, scene.instances, scene.layout, tol=1e-4)["group_instance"] == 5


def test_groups_instances_and_layout_are_consistent(tiny_scenes):
    for scene in tiny_scenes[:15]:
        assert set(np.unique(scene.groups)) <= {OTHER, FURNITURE, WALL, OPENING}
        assert np.all((scene.instances == -1) == (scene.groups == OTHER))
        table = instance_table(scene.layout)
        assert scene.instances.max() < len(table)
        for w in scene.layout.walls:  # every wall is seen
            assert np.any(scene.instances == w.id)
        assert len(scene.layout.doors) + len(scene.layout.windows) >= 1
        assert scene.points[:, :2].min() > 0 and abs(float(np.percentile(scene.points[scene.groups == OTHER, 2], 1))) < 0.05
        for o in scene.layout.doors + scene.layout.windows:
            assert o.wall_id in {w.id for w in scene.layout.walls}


def test_layout_text_is_short_and_in_spatiallm_order(tiny_scenes):
    import re

    for sc in tiny_scenes[:20] + [generate_scene(0), generate_scene(1)]:
        text = sc.layout_text()
        for num in re.findall(r"-?\d+\.\d+", text):  # every value on the 1 cm / 0.01 rad grid
            assert len(num.split(".")[1]) <= 2, num
        lay = sc.layout
        for w in lay.walls:  # corner a first by (y, x), walls sorted by (a, b) - SpatialLM's reorder
            assert (w.ay, w.ax) <= (w.by, w.bx) and w.az == 0.0 and w.bz == 0.0
        keys = [(w.ay, w.ax, w.by, w.bx) for w in lay.walls]
        assert keys == sorted(keys)
        for group in (lay.doors, lay.windows, lay.bboxes):
            assert [e.id for e in group] == list(range(len(group)))
            pos = [(e.position_y, e.position_x) for e in group]
            assert pos == sorted(pos)


# -- colours do not give the class away ---------------------------------------------------------
def _instance_means(scenes, group):
    means = []
    for sc in scenes:
        m = sc.groups == group
        for i in np.unique(sc.instances[m]):
            means.append(sc.colors[sc.instances == i].astype(float).mean(axis=0))
    return np.array(means)


def _max_t(a, b):
    """Largest per-channel Welch t statistic between two sets of (n, 3) mean colours."""
    se = np.sqrt(a.var(axis=0, ddof=1) / len(a) + b.var(axis=0, ddof=1) / len(b))
    return float(np.max(np.abs(a.mean(axis=0) - b.mean(axis=0)) / se))


def test_colours_independent_of_class(tiny_scenes):
    furn = _instance_means(tiny_scenes, FURNITURE)
    wall = _instance_means(tiny_scenes, WALL)
    opening = _instance_means(tiny_scenes, OPENING)
    floors = np.array([sc.colors[sc.groups == OTHER].astype(float).mean(axis=0) for sc in tiny_scenes])
    assert len(furn) > 100 and len(wall) > 100 and len(opening) > 40
    for a, b in ((furn, wall), (furn, opening), (wall, opening), (furn, floors), (wall, floors)):
        assert _max_t(a, b) < 4.0
    # the same statistic catches a class-dependent tint of 30/255 on the red channel
    tinted = furn + np.array([30.0, 0.0, 0.0])
    assert _max_t(tinted, wall) > 4.0


# -- shapes, clutter, openings -------------------------------------------------------------------
def test_l_shaped_and_multi_room_layouts():
    l_found = False
    for s in SEEDS:
        scene = generate_scene(s, TINY)
        rooms = _footprint(scene.layout)
        assert len(rooms) == 1
        poly = rooms[0]
        x0, y0, x1, y1 = poly.bounds
        if scene.stats["l_shaped"]:
            l_found = True
            assert len(scene.layout.walls) == 6
            assert poly.area < 0.92 * (x1 - x0) * (y1 - y0)  # a notch is missing
        else:
            assert len(scene.layout.walls) == 4
            assert poly.area == pytest.approx((x1 - x0) * (y1 - y0))
    assert l_found
    scenes = [generate_scene(s) for s in range(6)]
    counts = [len(_footprint(sc.layout)) for sc in scenes]
    assert max(counts) >= 2 and min(counts) >= 1
    assert counts == [sc.stats["num_rooms"] for sc in scenes]


def test_cluttered_touching_instances_without_overlap(tiny_scenes):
    touching = 0
    table_with_touching_chairs = False
    for sc in tiny_scenes:
        boxes = sc.layout.bboxes
        polys = [_box_poly(b) for b in boxes]
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                inter = polys[i].intersection(polys[j]).area
                assert inter < 0.012 * max(boxes[i].scale_x, boxes[i].scale_y, boxes[j].scale_x, boxes[j].scale_y)
                if polys[i].distance(polys[j]) < 0.02:
                    touching += 1
                    names = {boxes[i].class_name, boxes[j].class_name}
                    if names == {"dining_table", "chair"} or names == {"bed", "nightstand"}:
                        table_with_touching_chairs = True
        for b in boxes:
            assert -math.pi - 1e-9 <= b.angle_z < 0.0
            assert b.class_name in FURNITURE_CLASSES
            assert b.class_name.replace("_", " ") in SPATIALLM_EVAL_20
            assert b.position_z == pytest.approx(b.scale_z / 2)
    assert touching >= 20
    assert table_with_touching_chairs


def test_boxes_inside_rooms(tiny_scenes):
    for sc in tiny_scenes[:20]:
        room = _footprint(sc.layout)[0]
        for b in sc.layout.bboxes:
            assert room.buffer(0.01).contains(_box_poly(b))


def test_openings_are_thin_and_on_their_wall(tiny_scenes):
    leaf_checked = 0
    for s in range(15):
        sc = generate_scene(s, TINY_EXACT)
        walls = sc.layout.wall_lookup()
        table = instance_table(sc.layout)
        for inst_id, (kind, o) in enumerate(table):
            if kind not in ("door", "window"):
                continue
            w = walls[o.wall_id]
            a = np.array([w.ax, w.ay])
            d = np.array([w.bx - w.ax, w.by - w.ay]) / w.length
            n = np.array([-d[1], d[0]])
            centre = np.array([o.position_x, o.position_y])
            assert abs(float((centre - a) @ n)) < 1e-6  # centre on the wall's centre line
            s0 = float((centre - a) @ d)
            assert o.width / 2 <= s0 <= w.length - o.width / 2
            assert o.position_z - o.height / 2 >= -1e-9 and o.position_z + o.height / 2 <= w.height
            pts = sc.points[sc.instances == inst_id].astype(float)
            if len(pts) == 0:
                continue
            off = (pts[:, :2] - a) @ n
            assert np.all(np.abs(off) <= w.thickness / 2 + 1e-4)  # inside the wall slab
            if kind == "door":
                u = (pts[:, :2] - a) @ d
                inner = (np.abs(u - s0) < o.width / 2 - 0.02) & (pts[:, 2] > 0.02) & (pts[:, 2] < o.height - 0.02)
                if inner.sum() > 5:  # the leaf: one plane a few cm behind a wall face
                    depth = w.thickness / 2 - np.abs(off[inner])
                    assert np.ptp(off[inner]) < 1e-4
                    assert 0.01 - 1e-4 <= depth.min() and depth.max() <= 0.06 + 1e-4
                    leaf_checked += 1
    assert leaf_checked >= 5
    sc = tiny_scenes[0]  # the layout's door rectangle has no thickness beyond the wall's own
    assert all(o.width > 0.3 for o in sc.layout.doors)


def test_wall_points_lie_on_faces_or_tops():
    """Wall points lie on faces: at half the thickness from the centre line, or on top of the wall."""
    for s in range(6):
        sc = generate_scene(s, TINY_EXACT)
        for w in sc.layout.walls:
            pts = sc.points[sc.instances == w.id].astype(float)
            a = np.array([w.ax, w.ay])
            d = np.array([w.bx - w.ax, w.by - w.ay]) / w.length
            off = np.abs((pts[:, :2] - a) @ np.array([-d[1], d[0]]))
            on_face = np.abs(off - w.thickness / 2) < 1e-4
            on_top = np.abs(pts[:, 2] - w.height) < 1e-4
            assert np.all(on_face | on_top)
            assert on_face.mean() > 0.5


# -- inputs --------------------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_scene(-1)
    with pytest.raises(ValueError, match="non-negative integer"):
        generate_scene(1.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="SceneConfig"):
        generate_scene(0, {"points_per_m2": 10})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="door_width"):
        SceneConfig(door_width=(1.2, 0.6))
    with pytest.raises(ValueError, match="multi_room_probs"):
        SceneConfig(multi_room_probs=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="points_per_m2"):
        TINY.replace(points_per_m2=0.0)
    with pytest.raises(ValueError, match="summing to 1"):
        assign_splits(10, 0, (0.5, 0.2, 0.2))
    with pytest.raises(ValueError, match="n_scenes"):
        write_dataset(tmp_path / "x", 0, 0, TINY)


def test_splits_and_scene_seeds():
    sp = assign_splits(100, 0)
    assert (sp.count("train"), sp.count("val"), sp.count("test")) == (70, 15, 15)
    assert assign_splits(100, 0) == sp and assign_splits(100, 1) != sp
    assert scene_seeds(4, 5) == scene_seeds(4, 9)[:5]
    assert len(set(scene_seeds(4, 200))) == 200


# -- dataset on disk -----------------------------------------------------------------------------
def test_write_dataset_round_trip(tmp_path):
    out = tmp_path / "ds"
    rows = write_dataset(out, 4, 11, TINY)
    ids = [r["id"] for r in rows]
    for sid in ids:
        for sub, ext in (("pcd", "ply"), ("layout", "txt"), ("labels", "npy"), ("instances", "npy")):
            assert (out / sub / f"{sid}.{ext}").is_file()
    with open(out / "split.csv", newline="") as fh:
        split_rows = list(csv.DictReader(fh))
    assert [r["scene_id"] for r in split_rows] == ids
    assert {r["split"] for r in split_rows} <= {"train", "val", "test"}
    assert [r["split"] for r in split_rows] == [r["split"] for r in rows]
    with open(out / "metadata.csv", newline="") as fh:
        meta = list(csv.DictReader(fh))
    assert [m["id"] for m in meta] == ids
    for col in ("id", "pcd", "layout", "num_points", "min_opening_width", "num_furniture", "split"):
        assert col in meta[0]
    for m, r in zip(meta, rows):
        back = read_scene(out, m["id"])
        orig = generate_scene(int(m["seed"]), TINY)
        assert back.points.tobytes() == orig.points.tobytes()  # float32 survives the PLY exactly
        assert np.array_equal(back.colors, orig.colors)
        assert np.array_equal(back.groups, orig.groups) and np.array_equal(back.instances, orig.instances)
        assert int(m["num_points"]) == len(back.points)
        lay = Layout.from_file(str(out / m["layout"]))
        assert (len(lay.walls), len(lay.doors), len(lay.windows), len(lay.bboxes)) == (
            int(m["num_walls"]), int(m["num_doors"]), int(m["num_windows"]), int(m["num_furniture"]))
        assert lay.to_text() == orig.layout_text() and not lay.warnings
        assert float(m["min_opening_width"]) == min(o.width for o in lay.doors + lay.windows)
    # deterministic: a second write gives identical files
    again = tmp_path / "ds2"
    write_dataset(again, 4, 11, TINY)
    for rel in ["metadata.csv", "split.csv"] + [f"{s}/{ids[1]}.{e}" for s, e in
                                               (("pcd", "ply"), ("layout", "txt"), ("labels", "npy"))]:
        assert (out / rel).read_bytes() == (again / rel).read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_dataset(out, 2, 11, TINY)
    write_dataset(out, 2, 11, TINY, overwrite=True)
    assert sorted(p.name for p in (out / "pcd").iterdir()) == ["scene_00000.ply", "scene_00001.ply"]


def test_import_does_not_load_open3d():
    code = ("import sys; from spatiallm_rgbb.synth import generate_scene, SceneConfig; "
            "generate_scene(0, SceneConfig.tiny()); assert 'open3d' not in sys.modules, 'open3d imported'")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


# -- scenes that need reading --------------------------------------------------------------------
def test_invisible_openings_reuse_their_wall_face():
    """With invisible_openings an opening is its wall's face: same plane, same colour distribution and the same
    density; only the labels tell them apart (and the layout is unchanged)."""
    cfg = TINY_EXACT.replace(invisible_openings=True, colour_noise_std=0.0)
    checked = 0
    for s in range(8):
        plain, sc = generate_scene(s, TINY_EXACT), generate_scene(s, cfg)
        assert sc.layout.to_text() == plain.layout.to_text()
        assert not any(label_violations(sc.points, sc.groups, sc.instances, sc.layout).values())
        walls = sc.layout.wall_lookup()
        for inst_id, (kind, o) in enumerate(instance_table(sc.layout)):
            if kind not in ("door", "window"):
                continue
            w = walls[o.wall_id]
            pts, cols = sc.points[sc.instances == inst_id].astype(float), sc.colors[sc.instances == inst_id]
            if len(pts) < 5:
                continue
            a = np.array([w.ax, w.ay])
            d = np.array([w.bx - w.ax, w.by - w.ay]) / w.length
            off = (pts[:, :2] - a) @ np.array([-d[1], d[0]])
            assert np.allclose(np.abs(off), w.thickness / 2, atol=1e-4)  # flush with a face: no recess, no reveal
            wall_cols = sc.colors[(sc.instances == o.wall_id) & (sc.groups == WALL)]
            for side in np.unique(np.sign(off)):  # each face's opening part has exactly that face's colour
                assert {tuple(c) for c in cols[np.sign(off) == side]} <= {tuple(c) for c in wall_cols}
            checked += 1
    assert checked >= 8


def test_room_offset_moves_the_room_away_from_the_shift_origin():
    cfg = SceneConfig.reading()
    assert cfg.footprint_size == (2.5, 7.5)
    starts, sizes = [], []
    for s in range(12):
        sc = generate_scene(s, cfg)
        assert not any(label_violations(sc.points, sc.groups, sc.instances, sc.layout).values())
        lo = sc.points.min(axis=0)
        wall_lo = np.min([[w.ax, w.ay] for w in sc.layout.walls] + [[w.bx, w.by] for w in sc.layout.walls], axis=0)
        starts.append(wall_lo - lo[:2])  # where the walls start after SpatialLM's positive shift
        sizes.append(np.ptp([[w.ax, w.ay] for w in sc.layout.walls], axis=0))
        outside = (sc.groups == OTHER) & ((sc.points[:, 0] < wall_lo[0] - 0.3) | (sc.points[:, 1] < wall_lo[1] - 0.3))
        assert np.all(np.abs(sc.points[outside, 2]) < 0.05)  # the outside ground is a floor-level strip
    starts = np.array(starts)
    assert starts.max() > 1.0 and np.ptp(starts[:, 0]) > 0.8 and np.ptp(starts[:, 1]) > 0.8
    assert np.ptp(np.array(sizes)) > 2.0  # wide room sizes
    plain = generate_scene(0, TINY)
    assert np.array_equal(plain.points, generate_scene(0, TINY.replace(room_offset=(0.0, 0.0))).points)
