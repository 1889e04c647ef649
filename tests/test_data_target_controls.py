"""Click / target-only inputs and the paper's controls (seeded)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL, codes_to_groups, groups_to_codes
from spatiallm_rgbb.data.controls import (
    perturb_groups,
    random_code,
    scale_intensity,
    switch_groups,
    switch_instances,
)
from spatiallm_rgbb.data.lift import View, lift_views
from spatiallm_rgbb.data.target import (
    target_groups_from_indices,
    target_groups_from_pixel_index,
    target_groups_from_point_map,
)


def test_target_from_indices():
    g = target_groups_from_indices(5, [1, 3, 3])
    assert g.tolist() == [OTHER, FURNITURE, OTHER, FURNITURE, OTHER]
    assert target_groups_from_indices(3, np.array([True, False, True]), group="opening").tolist() == [3, 0, 3]
    with pytest.raises(ValueError, match="outside 0..4"):
        target_groups_from_indices(5, [5])
    with pytest.raises(ValueError, match="not other"):
        target_groups_from_indices(5, [1], group="other")
    with pytest.raises(ValueError, match="empty"):
        target_groups_from_indices(5, np.array([], dtype=int))


def _two_view_scene():
    rng = np.random.default_rng(3)
    pm0 = rng.uniform(0, 1, (4, 5, 3))
    pm1 = np.concatenate([pm0[:2], rng.uniform(2, 3, (2, 5, 3))], axis=0)  # shares its top half with view 0
    return [View(pm0), View(pm1)]


def test_target_from_reference_view_mask():
    views = _two_view_scene()
    res = lift_views(views, voxel_size=0.01)
    mask = np.zeros((4, 5), bool)
    mask[0, :3] = True
    g = target_groups_from_pixel_index(res.pixel_index[1], mask, res.points.shape[0])
    tgt = np.unique(res.pixel_index[1][mask])
    assert (g[tgt] == FURNITURE).all() and (g == FURNITURE).sum() == tgt.size == 3
    # only the target is active, everything else black
    assert set(np.unique(g).tolist()) == {OTHER, FURNITURE}
    with pytest.raises(ValueError, match=r"target mask has shape \(5, 4\), expected \(4, 5\)"):
        target_groups_from_pixel_index(res.pixel_index[1], mask.T, res.points.shape[0])


def test_target_from_point_map_on_a_foreign_cloud():
    scene = np.array([[0.011, 0.011, 0.011], [0.019, 0.012, 0.013], [0.5, 0.5, 0.5], [0.9, 0.9, 0.9]])
    pm = np.array([[[0.015, 0.015, 0.015], [0.91, 0.91, 0.91]]])
    mask = np.array([[True, False]])
    g = target_groups_from_point_map(scene, pm, mask, voxel_size=0.02, group="wall")
    assert g.tolist() == [WALL, WALL, OTHER, OTHER]
    with pytest.raises(ValueError, match="no scene point"):
        target_groups_from_point_map(scene + 5.0, pm, mask, voxel_size=0.02)
    with pytest.raises(ValueError, match="covers no valid"):
        target_groups_from_point_map(scene, pm, mask, valid=np.zeros((1, 2), bool))


def test_random_code_keeps_counts_and_is_seeded():
    g = np.repeat([0, 1, 2, 3], [50, 30, 15, 5])
    a, b, c = random_code(g, 7), random_code(g, 7), random_code(g, 8)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.bincount(a, minlength=4).tolist() == [50, 30, 15, 5]
    assert not np.array_equal(a, g)
    with pytest.raises(ValueError, match="seed"):
        random_code(g, None)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(0, 300), frac=st.floats(0, 1), seed=st.integers(0, 2**31 - 1))
def test_perturbation_changes_exactly_the_fraction(n, frac, seed):
    g = np.random.default_rng(seed).integers(0, 4, n)
    p = perturb_groups(g, frac, seed)
    assert np.array_equal(p, perturb_groups(g, frac, seed))
    assert int((p != g).sum()) == int(round(frac * n))
    assert ((p >= 0) & (p <= 3)).all()


def test_perturbation_reaches_every_other_group():
    g = np.zeros(3000, dtype=int)
    p = perturb_groups(g, 1.0, 0)
    counts = np.bincount(p, minlength=4)
    assert counts[0] == 0 and (counts[1:] > 900).all()
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        perturb_groups(g, 1.5, 0)


@settings(max_examples=30, deadline=None)
@given(groups=st.lists(st.integers(0, 3), min_size=1, max_size=50), s=st.sampled_from([1.0, 0.75, 0.5, 0.25]))
def test_intensity_scaling_round_trip(groups, s):
    g = np.array(groups)
    c = scale_intensity(groups_to_codes(g), s)
    assert np.array_equal(codes_to_groups(c), g)
    np.testing.assert_allclose(c.max(axis=1), np.where(g > 0, s, 0.0))


def test_intensity_bounds():
    with pytest.raises(ValueError, match=r"\(0, 1\]"):
        scale_intensity(np.zeros((1, 3)), 0.0)
    with pytest.raises(ValueError, match="invalid RGBB code"):
        scale_intensity(np.array([[1.0, 1.0, 0.0]]), 0.5)


def test_support_manipulation():
    g = np.array([0, 1, 2, 3, 1, 2])
    assert switch_groups(g, off=["wall"]).tolist() == [0, 1, 0, 3, 1, 0]
    assert switch_groups(g, only=["opening"]).tolist() == [0, 0, 0, 3, 0, 0]
    inst = np.array([-1, 10, 20, 30, 11, 21])
    assert switch_instances(g, inst, off=[10]).tolist() == [0, 0, 2, 3, 1, 2]
    assert switch_instances(g, inst, on={-1: "furniture"}, off=[20, 21]).tolist() == [1, 1, 0, 3, 1, 0]
    with pytest.raises(ValueError, match=r"instance ids \[99\] have no points"):
        switch_instances(g, inst, off=[99])
    with pytest.raises(ValueError, match="5 instance ids for 6 points"):
        switch_instances(g, inst[:5], off=[10])
    assert OPENING in switch_groups(g, off=[]).tolist()
