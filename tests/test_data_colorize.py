"""The preview PNG and the ``colorize`` command end to end on a generated tiny room."""

import argparse
import json

import numpy as np
import pytest

pytest.importorskip("open3d")

from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL  # noqa: E402
from spatiallm_rgbb.data import colorize as colorize_mod  # noqa: E402
from spatiallm_rgbb.data.oracle import oracle_from_text  # noqa: E402
from spatiallm_rgbb.data.ply import GROUP_PROPERTY, read_point_cloud, write_point_cloud  # noqa: E402
from spatiallm_rgbb.data.preview import render_preview  # noqa: E402
from spatiallm_rgbb.data.tiny_scene import tiny_room  # noqa: E402


def _pixel_fractions(png):
    from matplotlib.image import imread

    img = imread(str(png))[..., :3]
    flat = img.reshape(-1, 3)

    def near(c):
        return float((np.abs(flat - np.array(c)).max(axis=1) < 0.15).mean())

    return img, {"red": near((1, 0, 0)), "green": near((0, 1, 0)), "blue": near((0, 0, 1)),
                 "grey": near((0.35, 0.35, 0.35)), "white": near((1, 1, 1))}


def test_preview_png_is_written_and_not_blank(tmp_path):
    s = tiny_room(step=0.1)
    g = oracle_from_text(s.points, s.layout_text).groups
    out = render_preview(tmp_path / "sub" / "p.png", s.points, groups=g, title="tiny", dpi=60)
    img, frac = _pixel_fractions(out)
    assert img.shape[0] > 200 and img.shape[1] > 400
    assert frac["white"] < 0.97
    for k in ("red", "green", "blue", "grey"):
        assert frac[k] > 1e-4, (k, frac)
    with pytest.raises(ValueError, match="exactly one of groups or codes"):
        render_preview(tmp_path / "q.png", s.points)


def _cli(argv):
    parser = argparse.ArgumentParser(prog="spatiallm-rgbb")
    sub = parser.add_subparsers(dest="command", required=True)
    colorize_mod.register(sub)
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture()
def room_files(tmp_path):
    s = tiny_room(step=0.08)
    pcd = write_point_cloud(tmp_path / "scene.ply", s.points, colors=s.colors)
    layout = tmp_path / "scene.txt"
    layout.write_text(s.layout_text + "bbox_9=Bbox(chair,1.0,broken)\n")
    return s, pcd, layout


def test_colorize_from_layout_end_to_end(room_files, tmp_path, capsys):
    s, pcd, layout = room_files
    out, png = tmp_path / "scene_rgbb.ply", tmp_path / "scene.png"
    rc = _cli(["colorize", "--pcd", pcd, "--layout", str(layout), "--out", str(out), "--png", str(png)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "scene.txt:9:" in cap.err  # the unparsable line, by number
    assert "model input:" in cap.out
    back = read_point_cloud(out, label_property=GROUP_PROPERTY)
    src = read_point_cloud(pcd)
    expected = oracle_from_text(src.points, s.layout_text).groups
    np.testing.assert_array_equal(back.labels, expected)
    assert set(np.unique(back.labels).tolist()) == {OTHER, FURNITURE, WALL, OPENING}
    code_rgb = np.array([[0, 0, 0], [255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8)
    np.testing.assert_array_equal(back.colors, code_rgb[expected])
    _, frac = _pixel_fractions(png)
    assert frac["blue"] > 1e-4 and frac["white"] < 0.97


def test_colorize_from_labels_and_cleanup(room_files, tmp_path, capsys):
    s, pcd, layout = room_files
    g = oracle_from_text(s.points, s.layout_text).groups
    names = np.array(["floor", "sofa", "wall", "door"])[g]
    np.save(tmp_path / "labels.npy", names)
    (tmp_path / "map.json").write_text(json.dumps({"floor": "other"}))
    out = tmp_path / "from_labels.ply"
    rep = colorize_mod.colorize(pcd, str(out), labels=str(tmp_path / "labels.npy"),
                                label_map=str(tmp_path / "map.json"), groups_out=str(tmp_path / "g.npy"))
    np.testing.assert_array_equal(np.load(tmp_path / "g.npy"), g)
    assert rep.point_counts == np.bincount(g, minlength=4).tolist()
    assert rep.num_voxels == sum(rep.voxel_counts) and rep.num_voxels <= rep.num_written
    rep = colorize_mod.colorize(pcd, str(tmp_path / "clean.ply"), layout=str(layout), cleanup=True)
    assert rep.num_written < rep.num_points
    assert read_point_cloud(tmp_path / "clean.ply", label_property=GROUP_PROPERTY).labels.shape == (rep.num_written,)


def test_colorize_bad_input(room_files, tmp_path, capsys):
    s, pcd, layout = room_files
    np.save(tmp_path / "short.npy", np.array(["wall"] * 10))
    rc = _cli(["colorize", "--pcd", pcd, "--labels", str(tmp_path / "short.npy"), "--out", str(tmp_path / "o.ply")])
    assert rc == 2
    assert f"10 labels for {len(s.points)} points" in capsys.readouterr().err
    np.save(tmp_path / "odd.npy", np.array(["wall", "spaceship"] * (len(s.points) // 2)))
    rc = _cli(["colorize", "--pcd", pcd, "--labels", str(tmp_path / "odd.npy"), "--out", str(tmp_path / "o.ply")])
    assert rc == 2 and "'spaceship'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _cli(["colorize", "--pcd", pcd, "--labels", "a.npy", "--layout", "b.txt", "--out", "o.ply"])
    with pytest.raises(ValueError, match="exactly one semantic source"):
        colorize_mod.colorize(pcd, str(tmp_path / "o.ply"))
    pts = s.points.copy()
    pts[5] = np.nan
    nan_pcd = tmp_path / "nan.ply"
    with open(nan_pcd, "w") as f:  # open3d refuses to write NaN; write an ASCII PLY by hand
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty double x\nproperty double y\n"
                "property double z\nend_header\n")
        np.savetxt(f, pts)
    rc = _cli(["colorize", "--pcd", str(nan_pcd), "--layout", str(layout), "--out", str(tmp_path / "o.ply")])
    assert rc == 2 and "1 of" in capsys.readouterr().err
    rc = _cli(["colorize", "--pcd", str(nan_pcd), "--layout", str(layout), "--out", str(tmp_path / "o.ply"),
               "--drop_nonfinite"])
    assert rc == 0 and "dropped 1 rows" in capsys.readouterr().out
