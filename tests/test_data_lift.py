"""RGBB lifted from 2D masks through aligned point maps: exclusivity, fusion, support, view order."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL
from spatiallm_rgbb.data.lift import View, exclusive_groups, lift_views

VS = 0.1


def _view(xyz, furniture=None, wall=None, opening=None, valid=None, image=None):
    """A 1 x K view from K points."""
    pm = np.asarray(xyz, dtype=float).reshape(1, -1, 3)
    k = pm.shape[1]

    def m(x):
        return None if x is None else np.asarray(x, bool).reshape(1, k)

    return View(point_map=pm, valid=m(valid), furniture=m(furniture), wall=m(wall), opening=m(opening),
                image=None if image is None else np.asarray(image).reshape(1, k, 3))


def test_two_views_that_disagree():
    # point A (voxel 0): view 1 says wall on 2 pixels, view 2 says furniture on 1 pixel -> wall (2 vs 1)
    # point B (voxel 5): view 1 says wall, view 2 says opening -> tie -> opening (precedence)
    # point C (voxel 9): only view 2 sees it, no mask -> other
    a1, a2, a3 = [0.01, 0.01, 0.01], [0.05, 0.02, 0.03], [0.02, 0.06, 0.04]
    b1, b2 = [0.52, 0.01, 0.01], [0.55, 0.05, 0.05]
    c = [0.95, 0.05, 0.05]
    v1 = _view([a1, a2, b1], wall=[1, 1, 1])
    v2 = _view([a3, b2, c], furniture=[1, 0, 0], opening=[0, 1, 0])
    res = lift_views([v1, v2], voxel_size=VS)
    assert res.points.shape == (3, 3)
    assert res.groups.tolist() == [WALL, OPENING, OTHER]
    assert res.support.tolist() == [[1, 2, 0], [0, 1, 1], [0, 0, 0]]
    assert res.num_pixels.tolist() == [3, 2, 1]
    np.testing.assert_allclose(res.points[0], np.mean([a1, a2, a3], axis=0))
    assert res.pixel_index[0].tolist() == [[0, 0, 1]] and res.pixel_index[1].tolist() == [[0, 1, 2]]
    # another precedence flips the tie
    assert lift_views([v1, v2], voxel_size=VS, precedence="wall,opening,furniture").groups.tolist()[1] == WALL


def test_exclusivity_rules():
    f = np.array([1, 1, 0, 1], bool)
    w = np.array([1, 0, 1, 0], bool)
    o = np.array([0, 1, 0, 0], bool)
    g, conf = exclusive_groups(f, w, o)
    assert g.tolist() == [FURNITURE, OPENING, WALL, FURNITURE] and conf.tolist() == [True, True, False, False]
    g, _ = exclusive_groups(f, w, o, exclusivity="drop")
    assert g.tolist() == [OTHER, OTHER, WALL, FURNITURE]
    v = _view([[0.01, 0, 0], [0.31, 0, 0]], furniture=[1, 0], wall=[1, 1])
    r = lift_views([v], voxel_size=VS)
    assert r.groups.tolist() == [FURNITURE, WALL] and r.num_conflicts == [1]
    r = lift_views([v], voxel_size=VS, exclusivity="drop")
    assert r.groups.tolist() == [OTHER, WALL] and r.support[0].tolist() == [0, 0, 0]


def test_validity_min_support_and_colours():
    v = _view([[0.01, 0, 0], [0.02, 0, 0], [0.5, 0, 0]], wall=[1, 0, 1], valid=[1, 1, 0],
              image=[[10, 20, 30], [21, 40, 60], [255, 255, 255]])
    r = lift_views([v], voxel_size=VS)
    assert r.points.shape == (1, 3) and r.groups.tolist() == [WALL]
    assert r.colors.tolist() == [[16, 30, 45]]  # rounded mean (15.5 -> 16)
    assert r.pixel_index[0].tolist() == [[0, 0, -1]]
    assert lift_views([v], voxel_size=VS, min_support=2).groups.tolist() == [OTHER]


def test_bad_views():
    pm = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match=r"view 0: wall mask has shape \(3, 2\), expected \(2, 3\)"):
        lift_views([View(pm, wall=np.zeros((3, 2), bool))])
    bad = pm.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"1 valid pixels have non-finite xyz \(first at pixel \(1, 2\)\)"):
        lift_views([View(bad, name="cam7")])
    ok = lift_views([View(bad, valid=np.isfinite(bad).all(axis=2))])
    assert ok.num_pixels.sum() == 5
    with pytest.raises(ValueError, match="images are given for some views only"):
        lift_views([View(pm, image=np.zeros((2, 3, 3))), View(pm)])
    with pytest.raises(ValueError, match="no views"):
        lift_views([])
    with pytest.raises(ValueError, match="none of the 1 views has a valid pixel"):
        lift_views([View(pm, valid=np.zeros((2, 3), bool))])
    with pytest.raises(ValueError, match="point map must have shape"):
        lift_views([View(np.zeros((2, 3)))])


def _random_views(rng, n_views):
    views = []
    for _ in range(n_views):
        h, w = rng.integers(1, 5, size=2)
        # coordinates in a 3 x 3 x 2 block of voxels so views collide, with float noise in the voxel
        base = rng.integers(0, 3, size=(h, w, 3)).astype(float)
        pm = (base + rng.uniform(0.05, 0.95, size=(h, w, 3))) * VS
        masks = rng.random((3, h, w)) < 0.4
        views.append(View(pm, valid=rng.random((h, w)) < 0.85, furniture=masks[0], wall=masks[1],
                          opening=masks[2], image=rng.integers(0, 256, size=(h, w, 3))))
    # a second view of exactly the same pixels (other masks): identical xyz records occur
    if n_views > 1:
        v0 = views[0]
        masks = rng.random((3,) + v0.valid.shape) < 0.4
        views[1] = View(v0.point_map.copy(), valid=v0.valid, furniture=masks[0], wall=masks[1],
                        opening=masks[2], image=v0.image)
    return views


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_views=st.integers(1, 4), data=st.data())
def test_view_order_invariance(seed, n_views, data):
    views = _random_views(np.random.default_rng(seed), n_views)
    if not any(v.valid.any() for v in views):
        return
    perm = data.draw(st.permutations(list(range(n_views))))
    for exclusivity in ("precedence", "drop"):
        a = lift_views(views, voxel_size=VS, exclusivity=exclusivity)
        b = lift_views([views[i] for i in perm], voxel_size=VS, exclusivity=exclusivity)
        assert np.array_equal(a.points, b.points)  # bit-identical, not just close
        assert np.array_equal(a.colors, b.colors)
        assert np.array_equal(a.groups, b.groups)
        assert np.array_equal(a.support, b.support)
        assert np.array_equal(a.num_pixels, b.num_pixels)
        for j, i in enumerate(perm):
            assert np.array_equal(b.pixel_index[j], a.pixel_index[i])
        # support is the per-point count of foreground pixels, groups its argmax
        assert (a.support.sum(axis=1) <= a.num_pixels).all()
        fg = a.support.max(axis=1) > 0
        assert (a.groups[~fg] == OTHER).all()
        assert (a.support[fg, a.groups[fg] - 1] == a.support[fg].max(axis=1)).all()
