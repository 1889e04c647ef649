"""SpatialLM's training augmentation in the plugin's own data path (spatiallm_rgbb.data.augment + LayoutDataset):
SpatialLM's numbers, the layout moved like the points, the code computed before and following its points, train-mode
grid sampling, fresh draws per access, and SpatialLM's ``id,split`` split.csv."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spatiallm_rgbb.data import LayoutDataset, SceneRecord
from spatiallm_rgbb.data.augment import (
    RIGHT_ANGLES, SCALE_RANGE, Augmentation, augment_scene, draw_augmentation, drop_sparse_boxes, transform_layout,
    transform_points,
)
from spatiallm_rgbb.data.dataset import records_from_folder
from spatiallm_rgbb.data.oracle import oracle_groups
from spatiallm_rgbb.data.preprocess import preprocess_point_cloud
from spatiallm_rgbb.data.tiny_scene import tiny_room
from spatiallm_rgbb.layout import Layout


@pytest.fixture(scope="module")
def room():
    return tiny_room(step=0.1)


def test_draws_use_spatiallms_numbers(room):
    rng = np.random.default_rng(0)
    steps = {draw_augmentation(room.points, rng).angle_z for _ in range(60)}
    assert steps == set(RIGHT_ANGLES)
    free = [draw_augmentation(room.points, rng, random_rotation=True) for _ in range(60)]
    assert len({a.angle_z for a in free}) == 60 and all(0 <= a.angle_z < 2 * math.pi for a in free)
    assert all(SCALE_RANGE[0] <= a.scaling <= SCALE_RANGE[1] for a in free)
    c = free[0].center
    assert np.allclose(c, (room.points.min(0) + room.points.max(0)) / 2)


def test_points_and_layout_move_alike(room):
    layout = Layout.from_text(room.layout_text)
    aug = Augmentation(angle_z=0.7, scaling=1.2, center=np.array([1.0, 2.0, 0.5]))
    moved = transform_layout(layout, aug)
    for w0, w1 in zip(layout.walls, moved.walls):
        ends = transform_points(np.array([[w0.ax, w0.ay, w0.az], [w0.bx, w0.by, w0.bz]]), aug)
        assert np.allclose(ends, [[w1.ax, w1.ay, w1.az], [w1.bx, w1.by, w1.bz]])
        assert math.isclose(w1.height, w0.height * 1.2) and math.isclose(w1.thickness, w0.thickness * 1.2)
    for b0, b1 in zip(layout.bboxes, moved.bboxes):
        assert np.allclose(transform_points(b0.center[None], aug)[0], b1.center)
        assert np.allclose(b1.scale, b0.scale * 1.2) and -math.pi <= b1.angle_z < math.pi
        # the same solid: the moved corners, as a set, are the moved box's corners
        want = np.sort(np.round(transform_points(b0.corners(), aug), 6), axis=0)
        assert np.allclose(np.sort(np.round(b1.corners(), 6), axis=0), want, atol=1e-5)


def test_code_from_before_follows_points(room):
    """The oracle on the augmented scene names (almost) the same group as the code computed before it."""
    layout = Layout.from_text(room.layout_text)
    before = oracle_groups(room.points, layout)
    for seed in range(3):
        moved, moved_layout, _ = augment_scene(room.points, layout, np.random.default_rng(seed), random_rotation=True)
        assert moved.shape == room.points.shape
        after = oracle_groups(moved, moved_layout)
        assert (after == before).mean() > 0.97


def test_sparse_boxes_are_dropped_strictly():
    box = "bbox_0=Bbox(table,0.0,0.0,0.5,0.0,1.0,1.0,1.0)\n"
    layout = Layout.from_text(box)
    inside = np.random.default_rng(0).uniform(-0.4, 0.4, size=(101, 3)) + [0, 0, 0.5]
    assert len(drop_sparse_boxes(layout, inside).bboxes) == 1
    assert len(drop_sparse_boxes(layout, inside[:100]).bboxes) == 0  # SpatialLM keeps only > 100


def test_train_mode_grid_sampling_keeps_a_random_point_and_its_code(room):
    groups = oracle_groups(room.points, Layout.from_text(room.layout_text))
    a = preprocess_point_cloud(room.points, room.colors, groups=groups, rule="kept",
                               sample_rng=np.random.default_rng(1))
    b = preprocess_point_cloud(room.points, room.colors, groups=groups, rule="kept",
                               sample_rng=np.random.default_rng(2))
    test = preprocess_point_cloud(room.points, room.colors, groups=groups)
    assert len(a.kept_index) == len(b.kept_index) == len(test.kept_index)
    assert not np.array_equal(a.kept_index, b.kept_index)
    assert np.array_equal(a.groups, groups[a.kept_index])


def _records(room, n=2):
    return [SceneRecord(f"room{i}", points=room.points, colors=room.colors, layout=room.layout_text) for i in range(n)]


def test_dataset_augments_fresh_per_access_and_not_by_default(room, tokenizer):
    plain = LayoutDataset(_records(room), tokenizer)
    assert np.array_equal(plain[0]["point_clouds"].numpy(), plain[0]["point_clouds"].numpy())
    aug = LayoutDataset(_records(room), tokenizer, augment=True, random_rotation=True, seed=3)
    first, second = aug[0], aug[0]
    assert first["point_clouds"].shape[1] == 12
    assert not np.array_equal(first["point_clouds"].numpy(), second["point_clouds"].numpy())
    again = LayoutDataset(_records(room), tokenizer, augment=True, random_rotation=True, seed=3)
    assert np.array_equal(again[0]["point_clouds"].numpy(), first["point_clouds"].numpy())  # seeded
    assert first["labels"].shape == first["input_ids"].shape
    with pytest.raises(TypeError, match="augment"):
        LayoutDataset(_records(room), tokenizer, augment="yes")


def test_split_csv_with_spatiallms_id_column(tmp_path, room):
    from spatiallm_rgbb.data.ply import write_point_cloud

    for sid in ("a", "b"):
        (tmp_path / "pcd").mkdir(exist_ok=True)
        (tmp_path / "layout").mkdir(exist_ok=True)
        write_point_cloud(str(tmp_path / "pcd" / f"{sid}.ply"), room.points, colors=room.colors.astype(np.uint8))
        (tmp_path / "layout" / f"{sid}.txt").write_text(room.layout_text)
    (tmp_path / "split.csv").write_text("id,split\na,train\nb,val\n")
    assert [r.scene_id for r in records_from_folder(tmp_path, split="train")] == ["a"]
    (tmp_path / "split.csv").write_text("name,split\na,train\n")
    with pytest.raises(ValueError, match="'scene_id' \\(or SpatialLM's 'id'\\)"):
        records_from_folder(tmp_path, split="train")
