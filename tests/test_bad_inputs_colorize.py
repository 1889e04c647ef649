"""Bad input to ``spatiallm-rgbb colorize``: exit code 2, one ``error:`` line naming the offending thing, no traceback.

Also: an output that is one of the inputs (also through a symlink or a relative path) is refused before any work and
the input is left untouched; an empty layout or an unknown class is a notice, not an error.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip("open3d")

from bad_inputs_util import assert_command_error, rows, run_command  # noqa: E402

from spatiallm_rgbb.data.ply import write_point_cloud  # noqa: E402
from spatiallm_rgbb.data.tiny_scene import tiny_room  # noqa: E402

ROOM = "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)\nbbox_0=Bbox(sofa,2.0,2.0,0.5,0.0,1.0,0.5,1.0)\n"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("colorize_bad")
    s = tiny_room(step=0.2)
    pcd = write_point_cloud(d / "scene.ply", s.points, colors=s.colors)
    (d / "scene.txt").write_text(s.layout_text)
    n = len(s.points)
    np.save(d / "short.npy", np.array(["wall"] * 10))
    np.save(d / "odd.npy", np.array(["wall", "spaceship"] * (n // 2) + ["wall"] * (n % 2)))
    (d / "nan.txt").write_text(ROOM + "bbox_1=Bbox(chair,nan,1.0,0.5,0.0,0.5,0.5,1.0)\n")
    (d / "inf.txt").write_text("wall_0=Wall(0.0,0.0,0.0,inf,0.0,0.0,2.5,0.2)\n")
    (d / "bad.json").write_text("{not json")
    (d / "latin1.txt").write_bytes("wall_0=Wall(0,0,0,1,0,0,2,0.1) # caf\xe9".encode("latin-1"))
    (d / "garbage.ply").write_bytes(b"this is not a ply file\n" * 4)
    os.symlink(pcd, d / "link.ply")
    (d / "folder.ply").mkdir()
    pts = s.points.copy()
    pts[3] = np.nan
    with open(d / "nanpts.ply", "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty double x\nproperty double y\n"
                "property double z\nend_header\n")
        np.savetxt(f, pts)
    return d


def _argv(d, *extra, pcd="scene.ply", layout="scene.txt", out="o.ply"):
    argv = ["colorize", "--pcd", str(d / pcd) if pcd else None, "--out", str(d / out) if out else None]
    if layout:
        argv += ["--layout", str(d / layout)]
    return [a for a in argv if a is not None] + [str(x).replace("{d}", str(d)) for x in extra]


CASES = {
    "pcd_missing": (dict(pcd="missing.ply"), (), ("missing.ply",)),
    "pcd_is_a_folder": (dict(pcd="folder.ply"), (), ("folder.ply",)),
    "pcd_garbage": (dict(pcd="garbage.ply"), (), ("garbage.ply",)),
    "out_is_pcd": (dict(out="scene.ply"), (), ("--out", "--pcd", "same file")),
    "out_is_pcd_via_symlink": (dict(out="link.ply"), (), ("--out", "same file")),
    "out_is_layout": (dict(out="scene.txt"), (), ("--out", "--layout")),
    "png_is_pcd": ({}, ("--png", "{d}/scene.ply"), ("--png", "--pcd")),
    "groups_out_is_out": ({}, ("--groups_out", "{d}/o.ply"), ("--out", "--groups_out")),
    "out_folder_missing": (dict(out="no/such/dir/o.ply"), (), ("no/such/dir",)),
    "out_is_a_folder": (dict(out="folder.ply"), (), ("folder.ply", "folder")),
    "layout_missing": (dict(layout="missing.txt"), (), ("missing.txt",)),
    "layout_is_a_ply": (dict(layout="scene.ply"), (), ("spatiallm-rgbb colorize: error: --layout", "scene.ply",
                                                       "PLY point cloud")),
    "layout_not_utf8": (dict(layout="latin1.txt"), (), ("--layout", "latin1.txt", "UTF-8", "byte")),
    "layout_nan": (dict(layout="nan.txt"), (), ("nan.txt", "line 3", "position_x", "NaN / inf")),
    "layout_inf": (dict(layout="inf.txt"), (), ("inf.txt", "line 1", "wall.bx")),
    "labels_short": (dict(layout=None), ("--labels", "{d}/short.npy"), ("10 labels",)),
    "labels_unknown_class": (dict(layout=None), ("--labels", "{d}/odd.npy"), ("'spaceship'",)),
    "label_map_with_layout": ({}, ("--label_map", "{d}/bad.json"), ("--label_map", "--layout")),
    "label_map_bad_json": (dict(layout=None), ("--labels", "{d}/odd.npy", "--label_map", "{d}/bad.json"),
                           ("bad.json",)),
    "precedence_unknown_group": ({}, ("--precedence", "opening,sofa,wall"), ("sofa",)),
    "box_margin_negative": ({}, ("--box_margin", "-0.1"), ("box_margin",)),
    "floor_band_nan": ({}, ("--floor_band", "nan"), ("floor_band",)),
    "nan_points": (dict(pcd="nanpts.ply"), (), ("nanpts.ply", "1 of", "--drop_nonfinite")),
    "num_bins_zero": ({}, ("--num_bins", "0"), ("num_bins",)),
}


@pytest.mark.parametrize("case", rows(CASES))
def test_colorize_bad_input(files, case):
    kw, extra, names = case
    before = (files / "scene.ply").read_bytes()
    assert_command_error(_argv(files, *extra, **kw), *names)
    assert (files / "scene.ply").read_bytes() == before  # the input is never touched


def test_out_equal_to_pcd_through_a_relative_path(files):
    assert_command_error(["colorize", "--pcd", str(files / "scene.ply"), "--layout", str(files / "scene.txt"),
                          "--out", "./scene.ply"], "same file", cwd=str(files))


def test_missing_flag_value_is_argparse_usage_error(files):
    res = run_command(["colorize", "--pcd", str(files / "scene.ply"), "--out", str(files / "o.ply"), "--layout",
                       str(files / "scene.txt"), "--box_margin", "abc"])
    assert res.code == 2 and "Traceback" not in res.stderr and "--box_margin" in res.stderr


def test_empty_layout_and_unknown_class_are_notices(files):
    (files / "empty.txt").write_text("")
    res = run_command(_argv(files, layout="empty.txt", out="empty.ply"))
    assert res.code == 0, res.stderr
    assert "no walls, doors, windows or boxes" in res.stderr and "other (black)" in res.stderr
    (files / "odd.txt").write_text(ROOM + "bbox_1=Bbox(spaceship,1.0,1.0,0.5,0.0,0.5,0.5,1.0)\n")
    res = run_command(_argv(files, layout="odd.txt", out="odd.ply"))
    assert res.code == 0, res.stderr
    assert "'spaceship'" in res.stderr and "known" in res.stderr


def test_outputs_are_replaced_atomically(files, monkeypatch):
    """A failing write leaves the previous output intact (written to a temporary file, then swapped in)."""
    from spatiallm_rgbb.data import colorize as mod

    out = files / "atomic.ply"
    assert run_command(_argv(files, out="atomic.ply")).code == 0
    before = out.read_bytes()

    def broken(path, *a, **k):
        with open(path, "wb") as f:
            f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(mod, "write_point_cloud", broken)
    assert_command_error(_argv(files, out="atomic.ply"), "disk full")
    assert out.read_bytes() == before
    assert not [p for p in os.listdir(files) if "rgbb-tmp" in p]
