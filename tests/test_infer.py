"""``spatiallm-rgbb infer``: end to end on a tiny saved host, translation back to the input frame, semantic sources."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import spatiallm_rgbb as rgbb
import spatiallm_rgbb.infer as infer
from spatiallm_rgbb.codes import FURNITURE, OPENING, OTHER, WALL
from spatiallm_rgbb.layout import Layout

from ddp_worker import build_host, tokenizer

BINS_TEXT = (
    "wall_0=Wall(40,80,0,120,80,0,100,8)\n"
    "door_0=Door(wall_0,80,80,40,36,80)\n"
    "bbox_0=Bbox(sofa,640,320,20,640,100,50,40)\n"
    "not a layout line"
)
# BINS_TEXT at num_bins 1280 (world 0..32 m, heights / widths 0..25.6 m, scales 0..20 m, angle +-6.2832 rad),
# translated by (1, -2, 0.5) m
METRIC = {
    "wall": (2.0, 0.0, 0.5, 4.0, 0.0, 0.5, 2.0, 0.16),
    "door": (3.0, 0.0, 1.5, 0.72, 1.6),
    "bbox": (17.0, 6.0, 1.0, 0.0, 1.5625, 0.78125, 0.625),
}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A saved tiny host + tokenizer, a saved adapter, the tiny room as PLY, its oracle groups as labels."""
    from spatiallm_rgbb.data.oracle import oracle_from_text
    from spatiallm_rgbb.data.ply import write_point_cloud
    from spatiallm_rgbb.data.tiny_scene import tiny_room

    root = tmp_path_factory.mktemp("infer")
    build_host(wrap=False).save_pretrained(str(root / "model"))
    tokenizer().save_pretrained(str(root / "model"))
    adapted = build_host()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in rgbb.get_plugin(adapted).parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
    rgbb.save_adapter(adapted, root / "adapter")
    room = tiny_room(step=0.25)
    for name in ("scene", "other"):
        (root / "scenes").mkdir(exist_ok=True)
        write_point_cloud(str(root / "scenes" / f"{name}.ply"), room.points + (0.0 if name == "scene" else 0.3),
                          colors=room.colors)
    groups = oracle_from_text(room.points, room.layout_text).groups
    (root / "labels").mkdir()
    np.save(root / "labels" / "scene.npy", groups)
    (root / "layout.txt").write_text(room.layout_text)
    return {"root": root, "points": room.points, "colors": room.colors, "groups": groups}


def _args(files, *extra):
    root = files["root"]
    return ["-m", str(root / "model"), "--greedy", "--max_new_tokens", "12", "--device", "cpu",
            "--inference_dtype", "float32", *extra]


def _entities(layout):
    return {e.entity_label: e for e in layout.entities()}


def _values(entity):
    from dataclasses import fields

    skip = {"id", "wall_id", "class_name"}
    return tuple(float(getattr(entity, f.name)) for f in fields(entity) if f.name not in skip)


def test_prediction_text_is_undiscretized_and_translated_back():
    layout = infer.prediction_to_layout(BINS_TEXT, 1280, (1.0, -2.0, 0.5), source="pred")
    ents = _entities(layout)
    for kind, expected in METRIC.items():
        assert _values(ents[kind]) == pytest.approx(expected, abs=1e-9), kind
    assert ents["bbox"].class_name == "sofa" and ents["door"].wall_id == 0
    assert [w.line_number for w in layout.warnings] == [4]  # reported, not silently dropped


def test_infer_command_end_to_end_writes_the_models_layout(files, capsys, monkeypatch):
    root = files["root"]
    out = root / "pred.txt"
    seen = {}
    real = infer.scene.generate_layout_text

    def spy(model, tok, point_cloud, **kwargs):  # the real generation, its input and text recorded
        seen["rows"], seen["text"] = point_cloud, real(model, tok, point_cloud, **kwargs)
        return seen["text"]

    monkeypatch.setattr(infer.scene, "generate_layout_text", spy)
    rc = infer.main(["-p", str(root / "scenes" / "scene.ply"), "-o", str(out), "--adapter", str(root / "adapter"),
                     "--labels", str(root / "labels" / "scene.npy"), "--label_map", "groups",
                     *_args(files)])
    err = capsys.readouterr().err
    assert rc == 0, err
    # the file holds exactly the generated text, decoded from bins and moved back by the cloud's minimum corner
    offset = files["points"].astype(np.float32).min(axis=0).astype(np.float64)
    expected = infer.prediction_to_layout(seen["text"], 1280, tuple(offset), source="pred").to_text()
    assert seen["text"] and out.read_text() == expected
    # the model saw the labels as codes: one channel per voxel, each group's voxel count in the summary
    codes = seen["rows"][0, :, 9:]
    counts = [int((codes[:, k] > 0).sum()) for k in range(3)]
    assert all(counts) and int((codes > 0).sum(dim=1).max()) == 1
    black = int((codes.abs().sum(dim=1) == 0).sum())
    assert (f"input voxels: furniture {counts[0]}, wall {counts[1]}, opening {counts[2]}, other {black})" in err), err


def test_infer_translates_the_prediction_by_the_clouds_minimum_corner(files, monkeypatch, capsys):
    """The command's frame handling, with the model's text replaced by a known layout in bins."""
    root = files["root"]
    seen = {}

    def fake_generate(model, tok, point_cloud, **kwargs):
        seen["rows"] = point_cloud
        return BINS_TEXT

    monkeypatch.setattr(infer.scene, "generate_layout_text", fake_generate)
    out = root / "known.txt"
    rc = infer.main(["-p", str(root / "scenes" / "other.ply"), "-o", str(out), "--adapter", str(root / "adapter"),
                     "--no_cleanup", *_args(files)])
    assert rc == 0, capsys.readouterr().err
    offset = (files["points"] + 0.3).astype(np.float32).min(axis=0)  # the PLY stores float32 positions
    assert seen["rows"].shape[-1] == 12 and float(seen["rows"][0, :, 9:].abs().sum()) == 0.0  # no source: black
    assert float(seen["rows"][0, :, 3:6].min()) == pytest.approx(0.0, abs=1e-6)  # positive shift
    ents = _entities(Layout.from_text(out.read_text(), warn=False))
    shift = np.asarray(offset, dtype=np.float64) - np.array([1.0, -2.0, 0.5])
    wall = np.array(_values(ents["wall"]))
    np.testing.assert_allclose(wall[[0, 1, 2]], np.array(METRIC["wall"][:3]) + shift, atol=1e-6)
    np.testing.assert_allclose(wall[[3, 4, 5]], np.array(METRIC["wall"][3:6]) + shift, atol=1e-6)
    np.testing.assert_allclose(wall[6:], METRIC["wall"][6:], atol=1e-9)  # sizes are not translated
    bbox = np.array(_values(ents["bbox"]))
    np.testing.assert_allclose(bbox[:3], np.array(METRIC["bbox"][:3]) + shift, atol=1e-6)


def test_folder_input_needs_a_source_per_scene_and_an_output_folder(files, capsys):
    root = files["root"]
    rc = infer.main(["-p", str(root / "scenes"), "-o", str(root / "preds"), "--adapter", str(root / "adapter"),
                     "--labels", str(root / "labels"), "--label_map", "groups", *_args(files)])
    assert rc == 2 and "other.npy" in capsys.readouterr().err  # other.ply has no labels: named, nothing run
    assert not (root / "preds").exists()
    rc = infer.main(["-p", str(root / "scenes"), "-o", str(root / "preds"), "--adapter", str(root / "adapter"),
                     "--layout", str(root / "layout.txt"), *_args(files)])
    assert rc == 2 and "must be a folder" in capsys.readouterr().err
    rc = infer.main(["-p", str(root / "scenes"), "-o", str(root / "preds.txt"), *_args(files)])
    assert rc == 2 and "give an output folder" in capsys.readouterr().err
    rc = infer.main(["-p", str(root / "scenes"), "-o", str(root / "preds"), *_args(files)])  # plain host, no source
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in (root / "preds").iterdir()) == ["other.txt", "scene.txt"]


def test_a_semantic_source_needs_an_adapter(files, capsys):
    root = files["root"]
    rc = infer.main(["-p", str(root / "scenes" / "scene.ply"), "-o", str(root / "x.txt"),
                     "--layout", str(root / "layout.txt"), *_args(files)])
    assert rc == 2 and "needs --adapter" in capsys.readouterr().err


def test_the_console_script_has_the_infer_command(files):
    from spatiallm_rgbb.cli import build_parser

    argv = ["infer", "-p", "a.ply", "-o", "b.txt", "-m", "m", "--seed", "3"]
    args = build_parser(argv).parse_args(argv)
    assert args._run is infer.run and args.seed == 3 and args.top_k == 10 and args.temperature == 0.6


# ------------------------------------------------------------------------------------------------ sources
class _Cloud:
    def __init__(self, points, labels=None):
        self.points, self.labels, self.path = points, labels, "cloud.ply"


def test_sources_labels_layout_and_target(files, tmp_path):
    pts, groups = files["points"], files["groups"]
    names = np.array(["other", "chair", "wall", "window"])[groups]
    got, _ = infer.scene_groups(_Cloud(pts, names), infer.SemanticSource("labels", "labels.npy"), 0.025)
    np.testing.assert_array_equal(got, groups)
    got, notes = infer.scene_groups(_Cloud(pts), infer.SemanticSource("layout", str(files["root"] / "layout.txt")),
                                    0.025)
    np.testing.assert_array_equal(got, groups)
    assert set(np.unique(got)) == {OTHER, FURNITURE, WALL, OPENING}

    np.save(tmp_path / "t.npy", np.array([3, 5, 5]))
    got, _ = infer.scene_groups(_Cloud(pts), infer.SemanticSource("target", str(tmp_path / "t.npy"),
                                                                  target_group="opening"), 0.025)
    assert np.flatnonzero(got).tolist() == [3, 5] and set(got[[3, 5]]) == {OPENING}
    np.save(tmp_path / "bad.npy", np.array([len(pts)]))
    with pytest.raises(ValueError, match="bad.npy"):
        infer.scene_groups(_Cloud(pts), infer.SemanticSource("target", str(tmp_path / "bad.npy")), 0.025)


def test_lifted_masks_give_each_point_the_group_of_its_voxel(tmp_path):
    # 4 points 1 m apart seen in one 1 x 4 view with known masks; a 5th cloud point lies in no lifted voxel
    view_xyz = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    masks = {"furniture": [1, 0, 0, 0], "wall": [0, 1, 0, 1], "opening": [0, 0, 1, 1]}  # pixel 3: opening wins
    np.savez(tmp_path / "m.npz", point_map=view_xyz.reshape(1, 4, 3),
             **{k: np.array(v, dtype=bool).reshape(1, 4) for k, v in masks.items()})
    cloud = np.vstack([view_xyz + 0.005, [[5.0, 5.0, 5.0]]])
    got, notes = infer.scene_groups(_Cloud(cloud), infer.SemanticSource("masks", str(tmp_path / "m.npz")), 0.025)
    assert got.tolist() == [FURNITURE, WALL, OPENING, OPENING, OTHER]
    assert notes and "1 of 5 points" in notes[0]
    np.savez(tmp_path / "bad.npz", image=np.zeros((1, 4, 3)))
    with pytest.raises(ValueError, match="point_map"):
        infer.scene_groups(_Cloud(cloud), infer.SemanticSource("masks", str(tmp_path / "bad.npz")), 0.025)


def test_load_model_accepts_a_lora_bundle_as_adapter(files, tmp_path):
    from peft import PeftModel

    from spatiallm_rgbb.train import apply_lora, save_lora_bundle

    save_lora_bundle(apply_lora(build_host()), tmp_path / "bundle")
    model, tok = infer.load_model(str(files["root"] / "model"), str(tmp_path / "bundle"), "float32", "cpu")
    assert isinstance(model, PeftModel) and infer.is_wrapped_model(model) and infer.num_bins_of(model) == 1280
    result = infer.predict_layout(model, tok, files["points"], files["colors"], files["groups"], max_new_tokens=4,
                                  do_sample=False)
    assert result.group_counts[FURNITURE] > 0 and isinstance(result.text, str)


def test_layout_source_honours_box_margin(tmp_path):
    """infer's oracle source passes --box_margin through: a point 2 cm outside a box is furniture only with a margin."""
    from types import SimpleNamespace

    from spatiallm_rgbb.data.sources import SemanticSource, scene_groups

    path = tmp_path / "layout.txt"
    path.write_text("bbox_0=Bbox(sofa,2.0,2.0,0.5,0.0,1.0,1.0,1.0)\n")
    cloud = SimpleNamespace(points=np.array([[2.0, 2.52, 0.5], [2.0, 2.0, 0.5]]), labels=None, path="cloud.ply")
    tight, _ = scene_groups(cloud, SemanticSource("layout", str(path), box_margin=0.0), voxel_size=0.05)
    loose, _ = scene_groups(cloud, SemanticSource("layout", str(path), box_margin=0.05), voxel_size=0.05)
    assert tight.tolist() == [0, 1] and loose.tolist() == [1, 1]
