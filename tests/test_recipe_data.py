"""``spatiallm-rgbb train``'s data side without SpatialLM: per-record codes (oracle / labels / none), the checks
before the work (missing / unreadable PLY, unparsable gpt turn, labels of the wrong length), the code carried by
index through SpatialLM-style point dicts, and the output folder helpers (incomplete checkpoints, rgbb.* keys)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from recipe_data import write_records, write_scenes
from spatiallm_rgbb.cli import main
from spatiallm_rgbb.codes import groups_to_codes
from spatiallm_rgbb.data.ply import read_point_cloud
from spatiallm_rgbb.recipe import outputs
from spatiallm_rgbb.recipe.mm_codes import attach_codes, recording, recording_reader
from spatiallm_rgbb.recipe.options import RecipeOptions
from spatiallm_rgbb.recipe.preflight import check_datasets
from spatiallm_rgbb.recipe.scene_codes import CodeCache, layout_text_of, scene_groups


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("spl_dataset")
    ids = write_scenes(root, n=2)
    write_records(root, ids)
    return root, ids


def _args(root):
    return {"dataset": "tiny_train", "dataset_dir": str(root)}


def _messages(root, sid):
    text = (root / "layout" / f"{sid}.txt").read_text()
    return [{"role": "user", "content": "<point_cloud>Detect boxes."},
            {"role": "assistant", "content": f"<|layout_s|>{text}<|layout_e|>"}]


def test_oracle_and_labels_agree_on_most_points(dataset):
    root, ids = dataset
    cloud = read_point_cloud(root / "pcd" / f"{ids[0]}.ply")
    path = str(root / "pcd" / f"{ids[0]}.ply")
    oracle = scene_groups("oracle", cloud.points, path, _messages(root, ids[0]))
    labels = scene_groups("labels", cloud.points, path, _messages(root, ids[0]))
    assert oracle.shape == labels.shape == (len(cloud.points),)
    assert (oracle == labels).mean() > 0.9 and set(np.unique(oracle)) >= {1, 2}
    assert not scene_groups("none", cloud.points, path, []).any()


def test_code_cache_gives_codes_and_reuses(dataset):
    root, ids = dataset
    cloud = read_point_cloud(root / "pcd" / f"{ids[0]}.ply")
    cache = CodeCache("oracle")
    path = str(root / "pcd" / f"{ids[0]}.ply")
    a = cache.codes(cloud.points, path, _messages(root, ids[0]))
    b = cache.codes(cloud.points, path, _messages(root, ids[0]))
    assert a.shape == (len(cloud.points), 3) and a.dtype == np.float32 and np.array_equal(a, b)
    assert len(cache._store) == 1


def test_attach_codes_follows_points_by_index(dataset):
    """Rotation / scale keep rows; the code attached to the dict is the code of the same row as read."""
    root, ids = dataset
    path = str(root / "pcd" / f"{ids[0]}.ply")
    cloud = read_point_cloud(path)
    raw = []
    reader = recording_reader(lambda p: (read_point_cloud(p).points, read_point_cloud(p).colors))
    with recording(raw):
        points, colors = reader(path)
    points += 1.0  # SpatialLM's augmentation writes in place: the recorded copy must not move
    assert np.allclose(raw[0], cloud.points)
    angle = 0.5 * np.pi
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = [{"name": "pcd", "coord": (rot @ (cloud.points * 1.2).T).T, "color": colors}]
    attach_codes(moved, [_messages(root, ids[0])], [path], raw, CodeCache("labels"))
    expected = groups_to_codes(np.load(root / "labels" / f"{ids[0]}.npy"))
    assert np.array_equal(moved[0]["code"], expected)
    with pytest.raises(ValueError, match="after SpatialLM's augmentation"):
        attach_codes([{"coord": cloud.points[:-1]}], [_messages(root, ids[0])], [path], raw, CodeCache("none"))
    with pytest.raises(ValueError, match="recorded reads"):
        attach_codes(moved * 2, [_messages(root, ids[0])] * 2, [path] * 2, raw, CodeCache("none"))


def test_layout_text_missing_is_named():
    with pytest.raises(ValueError, match="rec 3: no turn holds a layout"):
        layout_text_of([{"role": "user", "content": "hi"}], "rec 3")


# ---------------------------------------------------------------------------------------------- preflight
def test_preflight_passes_on_a_good_dataset(dataset):
    root, ids = dataset
    report = check_datasets(_args(root), RecipeOptions())
    assert report.records == len(ids) and report.point_clouds == len(ids)
    assert check_datasets(_args(root), RecipeOptions(semantic_source="labels")).records == len(ids)


def _copy(dataset, tmp_path):
    import shutil

    root, ids = dataset
    dst = tmp_path / "ds"
    shutil.copytree(root, dst)
    return dst, ids


def _records(root):
    return json.loads((root / "tiny_train.json").read_text())


def test_preflight_missing_ply(dataset, tmp_path):
    root, ids = _copy(dataset, tmp_path)
    (root / "pcd" / f"{ids[1]}.ply").unlink()
    with pytest.raises(FileNotFoundError, match=f"dataset tiny_train record 1: point cloud pcd/{ids[1]}.ply not found"):
        check_datasets(_args(root), RecipeOptions())


def test_preflight_unreadable_ply(dataset, tmp_path):
    root, ids = _copy(dataset, tmp_path)
    ply = root / "pcd" / f"{ids[0]}.ply"
    ply.write_bytes(ply.read_bytes()[:400])  # truncated body
    with pytest.raises(ValueError, match="record 0: point cloud .* is unreadable"):
        check_datasets(_args(root), RecipeOptions())


def test_preflight_unparsable_gpt_turn(dataset, tmp_path):
    root, ids = _copy(dataset, tmp_path)
    recs = _records(root)
    recs[1]["conversations"][1]["value"] = "<|layout_s|>wall_0=Wall(1,2,oops)\n<|layout_e|>"
    (root / "tiny_train.json").write_text(json.dumps(recs))
    with pytest.raises(ValueError, match="record 1: the oracle cannot parse"):
        check_datasets(_args(root), RecipeOptions())
    check_datasets(_args(root), RecipeOptions(semantic_source="none"))  # no oracle: not its business


def test_preflight_labels_wrong_length(dataset, tmp_path):
    root, ids = _copy(dataset, tmp_path)
    lab = root / "labels" / f"{ids[0]}.npy"
    np.save(lab, np.load(lab)[:-3])
    with pytest.raises(ValueError, match=f"{ids[0]}.npy.*labels for .* points"):
        check_datasets(_args(root), RecipeOptions(semantic_source="labels"))


def test_preflight_unknown_dataset_and_no_info(dataset, tmp_path):
    root, _ = _copy(dataset, tmp_path)
    with pytest.raises(ValueError, match="'other' is not in"):
        check_datasets({"dataset": "other", "dataset_dir": str(root)}, RecipeOptions())
    (root / "dataset_info.json").unlink()
    with pytest.raises(FileNotFoundError, match="no dataset_info.json"):
        check_datasets(_args(root), RecipeOptions())


def test_preflight_error_through_the_cli(dataset, tmp_path, capsys):
    """The CLI's one error line for a bad record, before SpatialLM is even imported."""
    root, ids = _copy(dataset, tmp_path)
    (root / "pcd" / f"{ids[0]}.ply").unlink()
    cfg = tmp_path / "sft.yaml"
    cfg.write_text(f"dataset: tiny_train\ndataset_dir: {root}\n")
    code = main(["train", str(cfg), "--check_only"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith(f"spatiallm-rgbb train: error: dataset tiny_train record ") and "not found" in err[0]


# ---------------------------------------------------------------------------------------------- outputs
def test_set_aside_incomplete(tmp_path):
    for step, complete in ((2, True), (4, True), (6, False)):
        folder = tmp_path / f"checkpoint-{step}"
        folder.mkdir()
        if complete:
            (folder / outputs.COMPLETE_MARKER).write_text("{}")
    (tmp_path / "checkpoint-6.incomplete").mkdir()
    moved = outputs.set_aside_incomplete(tmp_path)
    assert [(a.name, b.name) for a, b in moved] == [("checkpoint-6", "checkpoint-6.incomplete-2")]
    from transformers.trainer_utils import get_last_checkpoint

    assert get_last_checkpoint(str(tmp_path)).endswith("checkpoint-4")
    assert outputs.set_aside_incomplete(tmp_path / "missing") == []


def test_rgbb_keys_and_stock_load_detection(tmp_path):
    import torch
    from safetensors.torch import save_file

    save_file({"rgbb.code_stem.weight": torch.zeros(2, 3), "model.x": torch.zeros(1)}, str(tmp_path / "model.safetensors"))
    assert outputs.rgbb_keys_in(tmp_path) == ["rgbb.code_stem.weight"]
    with pytest.raises(ValueError, match="1 rgbb.\\* tensors .* stock from_pretrained drops them"):
        outputs.check_rgbb_weights_used(torch.nn.Linear(1, 1), tmp_path)
    assert outputs.rgbb_keys_in(tmp_path / "nothing") == []
    with pytest.raises(FileNotFoundError, match="no rgbb_adapter/"):
        outputs.load_trained(tmp_path)


def test_infer_loads_a_trained_folder_wrapped_and_refuses_a_dropped_adapter(tmp_path, tokenizer):
    """A folder like the command's output_dir (host + rgbb.* tensors in model.safetensors + rgbb_adapter/) loads
    wrapped with the trained plugin weights; the same folder without rgbb_adapter/ is refused, not loaded bare."""
    import shutil

    import torch

    from spatiallm_rgbb import is_wrapped, wrap
    from spatiallm_rgbb.infer.loading import load_model
    from spatiallm_rgbb.models.reference import build_reference_host

    host, _ = build_reference_host(tokenizer=tokenizer, seed=1)
    wrap(host)
    with torch.no_grad():
        for p in host.rgbb.parameters():
            p.add_(0.01)
    host.save_pretrained(tmp_path / "out")  # the Trainer's save_model: the state dict with rgbb.*
    tokenizer.save_pretrained(tmp_path / "out")
    outputs.save_final_adapter(host, tmp_path / "out")
    model, _ = load_model(tmp_path / "out", dtype="float32", device="cpu")
    assert is_wrapped(model)
    for (name, a), b in zip(host.rgbb.state_dict().items(), model.rgbb.state_dict().values()):
        assert torch.equal(a, b), name
    shutil.rmtree(tmp_path / "out" / "rgbb_adapter")
    with pytest.raises(ValueError, match="rgbb.\\* tensors .* no rgbb_adapter/ folder"):
        load_model(tmp_path / "out", dtype="float32", device="cpu")
