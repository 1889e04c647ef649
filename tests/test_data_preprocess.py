"""SpatialLM-compatible preprocessing carrying the RGBB code through grid sampling."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL, groups_to_codes
from spatiallm_rgbb.data.preprocess import grid_size_for, preprocess_point_cloud
from spatiallm_rgbb.data.voxel import fnv_hash, pick_by_support

GS = grid_size_for(1280)


def _voxel_points(voxels, offsets):
    """Points at voxel * GS + offset * GS (offsets inside (0, 1), away from voxel faces)."""
    return (np.asarray(voxels, float) + np.asarray(offsets, float)) * GS


def test_grid_size():
    assert GS == 0.025 and grid_size_for(640) == 0.05
    with pytest.raises(ValueError):
        grid_size_for(0)


def test_rows_follow_the_host_transform():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-2.0, 3.0, (500, 3))
    cols = rng.integers(0, 256, (500, 3)).astype(np.uint8)
    g = rng.integers(0, 4, 500)
    pre = preprocess_point_cloud(pts, cols, groups=g)
    pc = pre.point_cloud
    assert pc.dtype == np.float32 and pc.shape[1] == 12
    np.testing.assert_array_equal(pre.offset, pts.min(axis=0))
    k = pre.kept_index
    np.testing.assert_allclose(pc[:, 3:6], (pts - pts.min(axis=0))[k], atol=1e-6)
    np.testing.assert_allclose(pc[:, 6:9], cols[k] / 127.5 - 1.0, atol=1e-6)
    grid = np.floor((pts - pts.min(axis=0)) / GS).astype(int)
    np.testing.assert_array_equal(pc[:, 0:3], grid[k])
    # one row per occupied voxel, rows in the host's key order
    assert len(np.unique(grid, axis=0)) == pc.shape[0]
    keys = fnv_hash(pc[:, 0:3].astype(np.int64))
    assert np.all(keys[:-1] <= keys[1:])
    # every input point maps to the row of its voxel
    np.testing.assert_array_equal(pc[pre.inverse, 0:3], grid)
    t = pre.tensor()
    assert isinstance(t, torch.Tensor) and tuple(t.shape) == (1, pc.shape[0], 12)


def test_majority_rule_and_ties():
    # voxels 1..4 along x (voxel 0 holds an anchor at the origin, so the shift keeps the grid as built)
    vox = [[1, 0, 0]] * 3 + [[2, 0, 0]] * 2 + [[3, 0, 0]] * 4 + [[4, 0, 0]] + [[0, 0, 0]]
    off = [[0.2, 0.2, 0.2], [0.5, 0.5, 0.5], [0.8, 0.8, 0.8]] + [[0.3, 0.3, 0.3], [0.7, 0.7, 0.7]] + \
        [[0.2, 0.2, 0.2], [0.4, 0.4, 0.4], [0.6, 0.6, 0.6], [0.8, 0.8, 0.8]] + [[0.5, 0.5, 0.5]] + [[0, 0, 0]]
    g = [WALL, WALL, OPENING] + [WALL, OPENING] + [FURNITURE, WALL, OTHER, OTHER] + [OTHER] + [OTHER]
    pts = _voxel_points(vox, off)
    pre = preprocess_point_cloud(pts, groups=np.array(g))
    by_voxel = {int(r[0]): grp for r, grp in zip(pre.point_cloud, pre.groups)}
    # 2 wall vs 1 opening -> wall; 1 vs 1 -> opening; furniture/wall/other/other -> other (majority)
    assert by_voxel == {0: OTHER, 1: WALL, 2: OPENING, 3: OTHER, 4: OTHER}
    pre = preprocess_point_cloud(pts, groups=np.array(g), rule="precedence")
    by_voxel = {int(r[0]): grp for r, grp in zip(pre.point_cloud, pre.groups)}
    assert by_voxel == {0: OTHER, 1: OPENING, 2: OPENING, 3: FURNITURE, 4: OTHER}
    pre = preprocess_point_cloud(pts, groups=np.array(g), precedence="wall,furniture,opening")
    assert {int(r[0]): grp for r, grp in zip(pre.point_cloud, pre.groups)}[2] == WALL
    pre = preprocess_point_cloud(pts, groups=np.array(g), rule="kept")
    assert np.array_equal(pre.groups, np.array(g)[pre.kept_index])
    assert pick_by_support(np.array([[5, 5, 5, 5], [0, 0, 0, 0], [1, 3, 3, 0]])).tolist() == [OPENING, OPENING,
                                                                                              FURNITURE]


def test_one_voxel_thick_door_in_a_wall_survives():
    # a wall one voxel thick (x voxel 4), 40 x 40 voxels in y-z; a door 8 x 16 voxels in it.
    # Every door voxel holds 2 wall points and 2 door points (50/50), every other wall voxel 4 wall points.
    ys, zs = np.meshgrid(np.arange(40), np.arange(40), indexing="ij")
    ys, zs = ys.reshape(-1), zs.reshape(-1)
    door = (ys >= 10) & (ys < 18) & (zs < 16)
    offs = np.array([[0.25, 0.25, 0.25], [0.25, 0.75, 0.75], [0.75, 0.25, 0.75], [0.75, 0.75, 0.25]])
    pts, grp = [], []
    for j, o in enumerate(offs):
        pts.append(_voxel_points(np.stack([np.full_like(ys, 4), ys, zs], axis=1), o))
        is_door_pt = door & (j in (1, 3))
        grp.append(np.where(is_door_pt, OPENING, WALL))
    pts.append(np.zeros((1, 3)))  # anchor at the origin: the positive shift keeps the voxel grid as built
    grp.append(np.array([OTHER]))
    pts, grp = np.concatenate(pts), np.concatenate(grp)
    pre = preprocess_point_cloud(pts, groups=grp)
    gc = pre.point_cloud[:, 0:3].astype(int)
    wall_rows = gc[:, 0] == 4
    rows_door = wall_rows & (gc[:, 1] >= 10) & (gc[:, 1] < 18) & (gc[:, 2] < 16)
    assert rows_door.sum() == door.sum() == 128
    assert (pre.groups[rows_door] == OPENING).all()
    assert (pre.groups[wall_rows & ~rows_door] == WALL).all()
    np.testing.assert_array_equal(pre.codes[rows_door], np.tile([0, 0, 1], (128, 1)))
    np.testing.assert_array_equal(pre.group_counts[rows_door][:, [WALL, OPENING]], np.full((128, 2), 2))


def test_codes_and_intensity():
    pts = _voxel_points([[1, 0, 0], [1, 0, 0], [5, 0, 0], [0, 0, 0]], [[0.2] * 3, [0.7] * 3, [0.5] * 3, [0] * 3])
    codes = np.array([[0.5, 0, 0], [1.0, 0, 0], [0, 0.25, 0], [0, 0, 0]])
    pre = preprocess_point_cloud(pts, codes=codes)
    by_voxel = {int(r[0]): r[9:12].tolist() for r in pre.point_cloud}
    assert by_voxel == {0: [0, 0, 0], 1: [0.75, 0, 0], 5: [0, 0.25, 0]}
    pre = preprocess_point_cloud(pts, codes=codes, intensity=0.5)
    assert {int(r[0]): r[9:12].tolist() for r in pre.point_cloud}[1] == [0.375, 0, 0]
    black = preprocess_point_cloud(pts)
    assert (black.codes == 0).all() and (black.point_cloud[:, 6:9] == -1).all()


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 200), s=st.sampled_from([1.0, 0.75, 0.5, 0.25]))
def test_code_round_trip_one_point_per_voxel(seed, n, s):
    rng = np.random.default_rng(seed)
    vox = rng.choice(40**3, size=n, replace=False)
    vox = np.stack(np.unravel_index(vox, (40, 40, 40)), axis=1) + 1
    pts = _voxel_points(vox, rng.uniform(0.1, 0.9, (n, 3)))
    # an anchor at the origin: the positive shift (min subtraction) then keeps the voxel grid as built
    pts = np.concatenate([pts, np.zeros((1, 3))])
    g = rng.integers(0, 4, n + 1)
    pre = preprocess_point_cloud(pts, groups=g, intensity=s)
    assert pre.point_cloud.shape[0] == n + 1
    assert np.array_equal(pre.groups, g[pre.kept_index])
    np.testing.assert_array_equal(pre.codes, groups_to_codes(g[pre.kept_index]) * np.float32(s))
    assert np.array_equal(np.sort(pre.kept_index), np.arange(n + 1))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_voxel_code_comes_from_its_points(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    pts = rng.uniform(0, 0.15, (n, 3))  # about 6^3 voxels, several points each
    g = rng.integers(0, 4, n)
    pre = preprocess_point_cloud(pts, groups=g)
    counts = np.zeros((pre.point_cloud.shape[0], 4), int)
    np.add.at(counts, (pre.inverse, g), 1)
    np.testing.assert_array_equal(counts, pre.group_counts)
    best = counts.max(axis=1)
    assert (counts[np.arange(len(best)), pre.groups] == best).all()  # the winner has the most points
    assert (counts[np.arange(len(best)), pre.groups] > 0).all()  # and is present in the voxel


def test_bad_input():
    with pytest.raises(ValueError, match="empty"):
        preprocess_point_cloud(np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"3 group labels for 4 points"):
        preprocess_point_cloud(np.zeros((4, 3)), groups=np.zeros(3, int))
    with pytest.raises(ValueError, match=r"colours have shape \(3, 3\), expected \(4, 3\)"):
        preprocess_point_cloud(np.zeros((4, 3)), colors=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="outside 0..255"):
        preprocess_point_cloud(np.zeros((2, 3)), colors=np.array([[0, 0, 0], [0, 300, 0]]))
    pts = np.array([[0, 0, 0], [np.nan, 1, 1], [1, 1, 1], [np.inf, 0, 0]], float)
    with pytest.raises(ValueError, match=r"2 of 4 points have non-finite coordinates \(first at row 1\)"):
        preprocess_point_cloud(pts, where="scene.ply")
    pre = preprocess_point_cloud(pts, groups=np.array([1, 2, 3, 0]), drop_nonfinite=True)
    assert pre.num_dropped == 2 and pre.point_cloud.shape[0] == 2
    assert pre.inverse[1] == -1 and pre.inverse[3] == -1
    assert sorted(pre.kept_index.tolist()) == [0, 2]
    with pytest.raises(ValueError, match="invalid RGBB code"):
        preprocess_point_cloud(np.zeros((1, 3)), codes=np.array([[1.0, 1.0, 0.0]]))
    with pytest.raises(ValueError, match="group ids must be in 0..3"):
        preprocess_point_cloud(np.zeros((1, 3)), groups=np.array([4]))
