"""``spatiallm-rgbb visualize``: the written .rrd read back (entity paths, instance counts), in the input frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("open3d")
pytest.importorskip("rerun")

from bad_inputs_util import assert_command_error, run_command  # noqa: E402

from spatiallm_rgbb.codes import FURNITURE, OTHER  # noqa: E402
from spatiallm_rgbb.data.oracle import oracle_labels  # noqa: E402
from spatiallm_rgbb.data.ply import write_point_cloud  # noqa: E402
from spatiallm_rgbb.data.tiny_scene import tiny_room  # noqa: E402
from spatiallm_rgbb.layout import Layout  # noqa: E402
from spatiallm_rgbb.viz.rrd import entity_counts, read_rrd  # noqa: E402
from spatiallm_rgbb.viz.scene import code_colors, layout_entities  # noqa: E402


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("viz")
    s = tiny_room(step=0.15)
    write_point_cloud(d / "room.ply", s.points, colors=s.colors)
    (d / "gt.txt").write_text(s.layout_text)
    pred = Layout.from_text(s.layout_text)
    pred.bboxes = pred.bboxes[:1]  # a prediction with one box only
    (d / "pred.txt").write_text(pred.to_text())
    return d, s, Layout.from_text(s.layout_text), pred


def test_rrd_holds_the_cloud_twice_and_both_layouts(scene, tmp_path):
    d, s, gt, pred = scene
    out = tmp_path / "scene.rrd"
    res = run_command(["visualize", "-p", d / "room.ply", "-l", d / "gt.txt", "--pred", d / "pred.txt",
                       "--save", out])
    assert res.code == 0, res.stderr
    counts = entity_counts(out)
    n = len(s.points)
    assert counts["world/points/original"] == n and counts["world/points/rgbb"] == n
    assert counts["world/gt/walls"] == 4 * len(gt.walls)  # four vertices per wall quad
    assert counts["world/gt/boxes"] == len(gt.bboxes) and counts["world/pred/boxes"] == 1
    assert counts["world/gt/doors"] == len(gt.doors) and counts["world/gt/windows"] == len(gt.windows)
    assert counts["world/pred/walls"] == 4 * len(pred.walls)
    comps = read_rrd(out)["world/gt/boxes"]
    assert max(comps.values()) == len(gt.bboxes) and len(comps) >= 4  # centres, sizes, rotations, labels, colour


def test_max_points_and_a_labels_source(scene, tmp_path):
    d, s, gt, _ = scene
    g = oracle_labels(s.points, gt).groups
    np.save(d / "labels.npy", np.array(["floor", "sofa", "wall", "door"])[g])
    out = tmp_path / "labels.rrd"
    res = run_command(["visualize", "-p", d / "room.ply", "--labels", d / "labels.npy", "--max_points", "100",
                       "--save", out])
    assert res.code == 0, res.stderr
    counts = entity_counts(out)
    assert counts["world/points/rgbb"] == 100 and not any(k.startswith("world/gt") for k in counts)


def test_layout_entities_are_in_the_input_frame():
    lay = Layout.from_text("wall_0=Wall(1.0,2.0,0.0,5.0,2.0,0.0,2.5,0.2)\ndoor_0=Door(wall_0,2.0,2.0,1.0,0.8,2.0)\n"
                           f"bbox_0=Bbox(sofa,3.0,4.0,0.4,{math.pi / 2},2.0,1.0,0.8)\n")
    ents = layout_entities(lay)
    np.testing.assert_allclose(ents["walls"]["vertices"], [[1, 2, 0], [5, 2, 0], [5, 2, 2.5], [1, 2, 2.5]])
    np.testing.assert_allclose(ents["doors"]["centers"], [[2.0, 2.0, 1.0]])
    np.testing.assert_allclose(ents["doors"]["half_sizes"], [[0.4, 0.1, 1.0]])  # width x wall thickness x height
    np.testing.assert_allclose(ents["boxes"]["centers"], [[3.0, 4.0, 0.4]])
    np.testing.assert_allclose(ents["boxes"]["quaternions"], [[0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)]],
                               atol=1e-6)
    assert ents["boxes"]["labels"].tolist() == ["sofa"]
    rgb = code_colors(np.array([FURNITURE, OTHER]))
    assert rgb[0].tolist() == [255, 0, 0] and rgb[1].tolist() == [90, 90, 90]


@pytest.mark.parametrize("extra, names", [
    (["-l", "missing.txt"], ("missing.txt",)),
    (["--radius", "-1"], ("--radius",)),
    (["--labels", "a.npy", "--masks", "b.npz"], ("--labels", "--masks")),
    (["--label_map", "m.json"], ("--label_map",)),
])
def test_bad_input(scene, tmp_path, extra, names):
    d, *_ = scene
    assert_command_error(["visualize", "-p", d / "room.ply", *extra, "--save", tmp_path / "x.rrd"], *names,
                         cwd=str(tmp_path))


def test_missing_rerun_names_the_extra(scene, tmp_path, monkeypatch):
    import sys

    d, *_ = scene
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    assert_command_error(["visualize", "-p", d / "room.ply", "--save", tmp_path / "x.rrd"],
                         "pip install spatiallm-rgbb[viz]")
