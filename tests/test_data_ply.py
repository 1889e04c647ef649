"""PLY round trips through open3d, labels from properties / .npy, cleanup keeping labels."""

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from spatiallm_rgbb.codes import FURNITURE, OPENING, WALL, groups_to_codes  # noqa: E402
from spatiallm_rgbb.data.ply import (  # noqa: E402
    GROUP_PROPERTY,
    cleanup,
    colors_to_uint8,
    read_point_cloud,
    voxel_downsample,
    write_point_cloud,
)


def _ascii_ply(path, pts, cols, labels):
    with open(path, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty double x\nproperty double y\n"
                "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
                "property int label\nend_header\n")
        for p, c, lab in zip(pts, cols, labels):
            f.write(f"{float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {c[0]} {c[1]} {c[2]} {lab}\n")


def test_read_colours_and_label_property(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (50, 3))
    cols = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    cols[0] = [200, 200, 200]  # SpatialLM's truncation would read 199
    labels = rng.integers(-1, 40, 50)
    path = tmp_path / "scene.ply"
    _ascii_ply(path, pts, cols, labels)
    cd = read_point_cloud(path, label_property="label")
    np.testing.assert_array_equal(cd.points, pts)
    np.testing.assert_array_equal(cd.colors, cols)
    np.testing.assert_array_equal(cd.labels, labels)
    with pytest.raises(ValueError, match=r"no per-point property 'semantic'; the file has .*label"):
        read_point_cloud(path, label_property="semantic")
    np.save(tmp_path / "labels.npy", labels[:-1])
    with pytest.raises(ValueError, match="49 labels for 50 points"):
        read_point_cloud(path, labels_path=tmp_path / "labels.npy")
    np.save(tmp_path / "names.npy", np.array(["wall"] * 50))
    assert read_point_cloud(path, labels_path=tmp_path / "names.npy").labels.tolist() == ["wall"] * 50
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        read_point_cloud(tmp_path / "nope.ply")


def test_write_read_round_trip_with_codes(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 4, (200, 3)).astype(np.float32).astype(np.float64)
    g = rng.integers(0, 4, 200)
    inst = rng.integers(0, 7, 200)
    path = write_point_cloud(tmp_path / "out" / "rgbb.ply", pts, groups=g, labels={"instance": inst})
    cd = read_point_cloud(path, label_property=GROUP_PROPERTY)
    np.testing.assert_array_equal(cd.points, pts)
    np.testing.assert_array_equal(cd.colors, (groups_to_codes(g) * 255).astype(np.uint8))
    np.testing.assert_array_equal(cd.labels, g)
    np.testing.assert_array_equal(read_point_cloud(path, label_property="instance").labels, inst)
    # legacy open3d sees the code as colours too
    leg = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(leg.colors), groups_to_codes(g), atol=1e-6)
    with pytest.raises(ValueError, match="integers"):
        write_point_cloud(tmp_path / "x.ply", pts, labels={"names": np.array(["a"] * 200)})
    with pytest.raises(ValueError, match=r"shape \(N, 3\) with N > 0"):
        write_point_cloud(tmp_path / "x.ply", np.zeros((0, 3)))


def test_colors_to_uint8():
    assert colors_to_uint8(np.array([[0.0, 0.5, 1.0]])).tolist() == [[0, 128, 255]]
    assert colors_to_uint8(np.array([[0.0, 12.0, 254.6]])).tolist() == [[0, 12, 255]]
    with pytest.raises(ValueError, match="0..255"):
        colors_to_uint8(np.array([[0.0, 300.0, 2.0]]))


def test_voxel_downsample_matches_open3d_and_keeps_labels():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 1, (3000, 3))
    cols = rng.integers(0, 256, (3000, 3)).astype(np.uint8)
    g = rng.integers(0, 4, 3000)
    vs = 0.1
    ds = voxel_downsample(pts, vs, colors=cols, groups=g, labels=g * 10)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    ref = np.asarray(pc.voxel_down_sample(vs).points)
    key = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
    np.testing.assert_allclose(key(ds.points), key(ref), atol=1e-12)
    # each voxel's group is a majority group of its points; generic labels agree here (labels = 10 * group)
    counts = np.zeros((ds.points.shape[0], 4), int)
    np.add.at(counts, (ds.inverse, g), 1)
    assert (counts[np.arange(len(ds.groups)), ds.groups] == counts.max(axis=1)).all()
    top = counts.max(axis=1, keepdims=True) == counts
    assert (ds.labels[top.sum(axis=1) == 1] == 10 * ds.groups[top.sum(axis=1) == 1]).all()
    # every input point maps to the averaged point of its own voxel (a voxel's mean lies in the voxel)
    vmin = pts.min(axis=0) - vs / 2
    np.testing.assert_array_equal(np.floor((ds.points[ds.inverse] - vmin) / vs), np.floor((pts - vmin) / vs))


def test_cleanup_keeps_each_points_label():
    rng = np.random.default_rng(3)
    # two labelled slabs and a few far outliers
    wall = np.c_[rng.uniform(0, 2, 4000), rng.uniform(0, 0.02, 4000), rng.uniform(0, 2, 4000)]
    sofa = np.c_[rng.uniform(0.5, 1.5, 3000), rng.uniform(0.5, 1.0, 3000), rng.uniform(0, 0.02, 3000)]
    far = rng.uniform(10, 11, (5, 3))
    pts = np.concatenate([wall, sofa, far])
    g = np.r_[np.full(4000, WALL), np.full(3000, FURNITURE), np.full(5, OPENING)]
    names = np.r_[np.full(4000, "wall"), np.full(3000, "sofa"), np.full(5, "junk")]
    cr = cleanup(pts, 0.05, colors=np.full((len(pts), 3), 100), groups=g, labels=names)
    assert cr.points.shape[0] < 0.5 * len(pts)
    assert (cr.inverse[-5:] == -1).all()  # the far points were removed as outliers
    kept = cr.inverse >= 0
    # a point's voxel keeps the point's label (the slabs do not share voxels)
    np.testing.assert_array_equal(cr.groups[cr.inverse[kept]], g[kept])
    np.testing.assert_array_equal(cr.labels[cr.inverse[kept]], names[kept])
    assert set(np.unique(cr.groups).tolist()) == {WALL, FURNITURE}
    assert (cr.colors == 100).all()
    with pytest.raises(ValueError, match="3 groups for 7005 points"):
        cleanup(pts, 0.05, groups=g[:3])


def test_malformed_and_truncated_ply_are_errors(tmp_path):
    # open3d itself returns uninitialized memory as points for these, with a printed warning only
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
                   "property double z\nend_header\n1 2 3\n4 five 6\n")
    with pytest.raises(ValueError, match=r"vertex 1 \(body line 2\): expected 3 numbers"):
        read_point_cloud(bad)
    short = tmp_path / "short.ply"
    short.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
                     "property double z\nend_header\n1 2 3\n4 5 6\n")
    with pytest.raises(ValueError, match="2 vertex lines for 3 declared"):
        read_point_cloud(short)
    good = write_point_cloud(tmp_path / "good.ply", np.ones((10, 3)), groups=np.zeros(10, int))
    data = open(good, "rb").read()
    trunc = tmp_path / "trunc.ply"
    trunc.write_bytes(data[:-7])
    with pytest.raises(ValueError, match=r"truncated PLY: the header declares 10 vertices of 19 bytes"):
        read_point_cloud(trunc)
    (tmp_path / "notply.ply").write_text("hello")
    with pytest.raises(ValueError, match="not a PLY"):
        read_point_cloud(tmp_path / "notply.ply")
