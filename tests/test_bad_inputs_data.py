"""Bad-input table: the PLY reader / writer, preprocessing, the training datasets and collators, and the
``synth`` / ``bench`` command arguments.

API rows assert the exception type and that the message names the bad file / record / field (and what was
expected); command rows assert exit code 2, one ``error:`` line naming the bad argument and no traceback.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from bad_inputs_util import assert_command_error, assert_raises_naming, rows

from spatiallm_rgbb.data.dataset import LayoutDataset, PointCloudCollator, SceneRecord, records_from_folder
from spatiallm_rgbb.data.ply import cleanup, load_labels, read_point_cloud, voxel_downsample, write_point_cloud
from spatiallm_rgbb.data.preprocess import preprocess_point_cloud
from spatiallm_rgbb.layout import LayoutParseError
from spatiallm_rgbb.synth.__main__ import main as synth_main
from spatiallm_rgbb.train.data import InMemorySceneDataset, MinimalSceneCollator, encode_sample

N = 6
POINTS = np.random.default_rng(0).random((N, 3)) * 2.0
GROUPS = np.array([0, 1, 2, 3, 0, 1])
ROOM = "wall_0=Wall(0.0,0.0,0.0,2.0,0.0,0.0,2.5,0.2)\nbbox_0=Bbox(chair,1.0,1.0,0.4,0.0,0.5,0.5,0.8)"


class Files:
    """A folder with an open3d-written binary and ASCII PLY of N points (+ helpers to write mutations)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.binary = Path(write_point_cloud(root / "b.ply", POINTS, groups=GROUPS))
        self.ascii = Path(write_point_cloud(root / "a.ply", POINTS, groups=GROUPS, ascii=True))

    def bytes_(self, name: str, data: bytes) -> str:
        (self.root / name).write_bytes(data)
        return str(self.root / name)

    def header_edit(self, old: bytes, new: bytes, source: str = "binary") -> str:
        data = (self.binary if source == "binary" else self.ascii).read_bytes()
        assert old in data, old
        return self.bytes_("m.ply", data.replace(old, new, 1))

    def body_lines(self, edit) -> str:
        head, body = self.ascii.read_bytes().split(b"end_header\n")
        lines = body.split(b"\n")
        edit(lines)
        return self.bytes_("m.ply", head + b"end_header\n" + b"\n".join(lines))

    def npy(self, name: str, arr) -> str:
        np.save(self.root / name, arr)
        return str(self.root / name)


@pytest.fixture
def fs(tmp_path) -> Files:
    return Files(tmp_path)


def _nan_x_binary(fs: Files, row: int) -> str:
    data = bytearray(fs.binary.read_bytes())
    start = data.index(b"end_header\n") + len(b"end_header\n")
    row_size = 3 * 4 + 3 + 4
    data[start + row * row_size : start + row * row_size + 4] = struct.pack("<f", math.nan)
    return fs.bytes_("nan.ply", bytes(data))


def _cut(fs: Files, fraction: float) -> str:
    data = fs.binary.read_bytes()
    return fs.bytes_("cut.ply", data[: int(len(data) * fraction)])


def _read(path, **kw):
    return read_point_cloud(path, **kw)


# (exception type, call(fs), names)
PLY = {
    "missing_file": (FileNotFoundError, lambda fs: _read(fs.root / "none.ply"), ["none.ply"]),
    "folder": (IsADirectoryError, lambda fs: _read(fs.root), ["folder"]),
    "not_a_ply": (ValueError, lambda fs: _read(fs.bytes_("t.ply", b"hello world\n")), ["t.ply", "not a PLY"]),
    "empty_file": (ValueError, lambda fs: _read(fs.bytes_("e.ply", b"")), ["e.ply", "not a PLY"]),
    "truncated_body": (ValueError, lambda fs: _read(_cut(fs, 0.9)), ["cut.ply", "truncated"]),
    "truncated_in_header": (ValueError, lambda fs: _read(_cut(fs, 0.3)), ["cut.ply", "end_header"]),
    "nothing_after_end_header": (ValueError, lambda fs: _read(fs.bytes_(
        "h.ply", fs.binary.read_bytes().split(b"end_header")[0] + b"end_header")), ["h.ply", "truncated"]),
    "bad_format": (ValueError, lambda fs: _read(fs.header_edit(b"binary_little_endian", b"binary_middle_endian")),
                   ["m.ply", "format"]),
    "bad_format_version": (ValueError, lambda fs: _read(fs.header_edit(b"endian 1.0", b"endian 2.0")),
                           ["m.ply", "format"]),
    "element_count_garbage": (ValueError, lambda fs: _read(fs.header_edit(b"vertex 6", b"vertex six")),
                              ["m.ply", "element"]),
    "element_count_negative": (ValueError, lambda fs: _read(fs.header_edit(b"vertex 6", b"vertex -6")),
                               ["m.ply", "element"]),
    "element_count_too_large": (ValueError, lambda fs: _read(fs.header_edit(b"vertex 6", b"vertex 600")),
                                ["m.ply", "truncated", "600 vertices"]),
    "unknown_property_type": (ValueError, lambda fs: _read(fs.header_edit(b"float x", b"float128 x")),
                              ["m.ply", "property"]),
    "no_x_property": (ValueError, lambda fs: _read(fs.header_edit(b"float x", b"float q")), ["m.ply", "x/y/z"]),
    "non_ascii_header": (ValueError, lambda fs: _read(fs.header_edit(b"Created by", b"Cr\xe9ated by")),
                         ["m.ply", "non-ASCII"]),
    "unknown_header_keyword": (ValueError, lambda fs: _read(fs.header_edit(b"comment", b"remark")),
                               ["m.ply", "keyword"]),
    "property_before_element": (ValueError, lambda fs: _read(fs.header_edit(
        b"element vertex 6\n", b"")), ["m.ply", "property"]),
    "ascii_body_not_numbers": (ValueError, lambda fs: _read(fs.body_lines(lambda ls: ls.__setitem__(3, b"a b c"))),
                               ["m.ply", "vertex 3"]),
    "ascii_body_truncated": (ValueError, lambda fs: _read(fs.body_lines(lambda ls: ls.__delitem__(slice(2, None)))),
                             ["m.ply", "truncated"]),
    "ascii_nan_xyz": (ValueError, lambda fs: _read(fs.body_lines(
        lambda ls: ls.__setitem__(2, b"nan 0 0 0 0 0 0"))), ["m.ply", "NaN/inf", "row 2"]),
    "ascii_inf_xyz": (ValueError, lambda fs: _read(fs.body_lines(
        lambda ls: ls.__setitem__(4, b"1 inf 0 0 0 0 0"))), ["m.ply", "NaN/inf", "row 4"]),
    "binary_nan_xyz": (ValueError, lambda fs: _read(_nan_x_binary(fs, 1)), ["nan.ply", "1 of 6", "row 1"]),
    "nonfinite_policy_unknown": (ValueError, lambda fs: _read(fs.binary, nonfinite="skip"), ["nonfinite", "'skip'"]),
    "label_property_missing": (ValueError, lambda fs: _read(fs.binary, label_property="label"),
                               ["b.ply", "'label'", "rgbb_group"]),
    "label_property_and_path": (ValueError, lambda fs: _read(fs.binary, label_property="rgbb_group",
                                                            labels_path=fs.npy("l.npy", GROUPS)), ["not both"]),
    "labels_wrong_length": (ValueError, lambda fs: _read(fs.binary, labels_path=fs.npy("l.npy", GROUPS[:4])),
                            ["l.npy", "4 labels for 6 points"]),
    "labels_missing_file": (FileNotFoundError, lambda fs: load_labels(fs.root / "none.npy"), ["none.npy"]),
    "labels_garbage_bytes": (ValueError, lambda fs: load_labels(fs.bytes_("g.npy", b"\x93NUMPY garbage")),
                             ["g.npy", "could not read labels"]),
    "labels_float_fraction": (ValueError, lambda fs: load_labels(fs.npy("f.npy", np.array([0.5, 1.0]))),
                              ["f.npy", "dtype"]),
    "labels_2d": (ValueError, lambda fs: load_labels(fs.npy("d.npy", np.zeros((3, 2), dtype=int))),
                  ["d.npy", "(N,)"]),
    "labels_object_pickle": (ValueError, lambda fs: load_labels(fs.npy("o.npy", np.array([{}, 1], dtype=object))),
                             ["o.npy", "could not read labels"]),
    "drop_nonfinite_all_nan": (ValueError, lambda fs: _read(fs.body_lines(lambda ls: [
        ls.__setitem__(i, b"nan nan nan 0 0 0 0") for i in range(N)]), drop_nonfinite=True), ["m.ply", "all 6"]),
    "write_nonfinite_points": (ValueError, lambda fs: write_point_cloud(fs.root / "w.ply", np.full((2, 3), np.nan)),
                               ["non-finite"]),
    "write_wrong_shape": (ValueError, lambda fs: write_point_cloud(fs.root / "w.ply", np.zeros((4, 2))), ["(N, 3)"]),
    "write_groups_wrong_length": (ValueError, lambda fs: write_point_cloud(fs.root / "w.ply", POINTS,
                                                                          groups=GROUPS[:3]), ["3 groups for 6"]),
    "write_float_label_property": (ValueError, lambda fs: write_point_cloud(
        fs.root / "w.ply", POINTS, labels={"seg": np.zeros(N)}), ["'seg'", "integers"]),
    "cleanup_nan_points": (ValueError, lambda fs: cleanup(np.array([[0, 0, 0], [np.nan, 0, 0]]), 0.1, where="scan"),
                           ["scan", "1 of 2", "row 1"]),
    "cleanup_labels_wrong_length": (ValueError, lambda fs: cleanup(POINTS, 0.1, labels=np.zeros(2)),
                                    ["2 labels for 6"]),
    "voxel_size_zero": (ValueError, lambda fs: voxel_downsample(POINTS, 0.0), ["voxel_size", "positive"]),
}


@pytest.mark.parametrize("case", rows(PLY))
def test_ply_bad_input(fs, case):
    exc_type, call, names = case
    assert_raises_naming(exc_type, call, *names, args=(fs,))


def test_ply_nonfinite_kept_on_request_and_counted_then_refused_by_preprocess(fs):
    cloud = read_point_cloud(fs.body_lines(lambda ls: ls.__setitem__(2, b"nan 0 0 0 0 0 3")), nonfinite="keep")
    assert cloud.num_nonfinite == 1 and np.isnan(cloud.points[2, 0])
    with pytest.raises(ValueError, match=r"scan\.ply: 1 of 6 points have non-finite coordinates \(first at row 2\)"):
        preprocess_point_cloud(cloud.points, where="scan.ply")


def test_ply_drop_nonfinite_keeps_the_rest_with_labels(fs):
    path = fs.body_lines(lambda ls: ls.__setitem__(2, b"nan 0 0 0 0 0 3"))
    with pytest.warns(UserWarning, match="dropped 1 of 6"):
        cloud = read_point_cloud(path, label_property="rgbb_group", nonfinite="drop")
    assert cloud.points.shape == (5, 3) and cloud.labels.tolist() == [0, 1, 3, 0, 1]


# -- preprocessing ---------------------------------------------------------------------------------------------
def _pre(**kw):
    kw.setdefault("where", "scan.ply")
    points = kw.pop("points", POINTS)
    return preprocess_point_cloud(points, **kw)


PREPROCESS = {
    "points_2_columns": (ValueError, lambda: _pre(points=np.zeros((4, 2))), ["scan.ply", "(N, 3)"]),
    "points_empty": (ValueError, lambda: _pre(points=np.zeros((0, 3))), ["scan.ply", "empty"]),
    "points_strings": (ValueError, lambda: _pre(points=np.array([["a", "b", "c"]])), ["scan.ply", "dtype"]),
    "points_bool": (ValueError, lambda: _pre(points=np.ones((2, 3), dtype=bool)), ["scan.ply", "bool"]),
    "points_nan": (ValueError, lambda: _pre(points=np.array([[0, 0, 0], [0, np.nan, 0.0]])), ["scan.ply", "row 1"]),
    "all_points_nan_dropped": (ValueError, lambda: _pre(points=np.full((3, 3), np.nan), drop_nonfinite=True),
                               ["scan.ply", "all 3"]),
    "colors_out_of_range": (ValueError, lambda: _pre(colors=np.full((N, 3), 300.0)), ["scan.ply", "0..255"]),
    "colors_nan": (ValueError, lambda: _pre(colors=np.full((N, 3), np.nan)), ["scan.ply", "not finite"]),
    "colors_wrong_shape": (ValueError, lambda: _pre(colors=np.zeros((N - 1, 3))), ["scan.ply", f"({N}, 3)"]),
    "colors_strings": (ValueError, lambda: _pre(colors=np.full((N, 3), "red")), ["scan.ply", "dtype"]),
    "groups_wrong_length": (ValueError, lambda: _pre(groups=GROUPS[:-1]), ["scan.ply", f"5 group labels for {N}"]),
    "groups_out_of_range": (ValueError, lambda: _pre(groups=np.array([0, 1, 2, 3, 4, 7])), ["0..3", "e.g. 4"]),
    "groups_strings": (ValueError, lambda: _pre(groups=np.array(["wall"] * N)), ["scan.ply", "group ids"]),
    "groups_fractional": (ValueError, lambda: _pre(groups=GROUPS + 0.5), ["integers"]),
    "groups_and_codes": (ValueError, lambda: _pre(groups=GROUPS, codes=np.zeros((N, 3))), ["not both"]),
    "codes_two_channels": (ValueError, lambda: _pre(codes=np.tile([1.0, 1.0, 0.0], (N, 1))), ["scan.ply codes"]),
    "codes_wrong_shape": (ValueError, lambda: _pre(codes=np.zeros((N, 4))), ["scan.ply", f"({N}, 3)"]),
    "intensity_zero": (ValueError, lambda: _pre(intensity=0.0), ["intensity", "(0, 1]"]),
    "intensity_nan": (ValueError, lambda: _pre(intensity=math.nan), ["intensity", "nan"]),
    "intensity_string": (ValueError, lambda: _pre(intensity="high"), ["intensity", "'high'"]),
    "num_bins_zero": (ValueError, lambda: _pre(num_bins=0), ["num_bins", "0"]),
    "num_bins_fraction": (ValueError, lambda: _pre(num_bins=2.5), ["num_bins", "2.5"]),
    "num_bins_string": (ValueError, lambda: _pre(num_bins="1280"), ["num_bins", "'1280'"]),
    "rule_unknown": (ValueError, lambda: _pre(rule="loudest"), ["voxel rule", "'loudest'"]),
}


@pytest.mark.parametrize("case", rows(PREPROCESS))
def test_preprocess_bad_input(case):
    exc_type, call, names = case
    assert_raises_naming(exc_type, call, *names)


# -- dataset records and LayoutDataset -------------------------------------------------------------------------
def _rec(**kw) -> SceneRecord:
    kw.setdefault("points", POINTS)
    kw.setdefault("layout", ROOM)
    return SceneRecord("room7", **kw)


def _load(**kw):
    return _rec(**kw).load()


def _folder(root: Path, split_csv=None, layouts=True) -> Path:
    ds = root / "ds"
    for sub in ("pcd", "layout"):
        (ds / sub).mkdir(parents=True)
    for sid in ("s0", "s1"):
        write_point_cloud(ds / "pcd" / f"{sid}.ply", POINTS)
        if layouts:
            (ds / "layout" / f"{sid}.txt").write_text(ROOM)
    if split_csv is not None:
        (ds / "split.csv").write_text(split_csv)
    return ds


RECORDS = {
    "no_points_no_path": (ValueError, lambda r: _load(points=None), ["room7", "pcd_path"]),
    "no_layout_no_path": (ValueError, lambda r: SceneRecord("room7", points=POINTS).load(), ["room7", "layout_path"]),
    "pcd_path_missing": (FileNotFoundError, lambda r: _load(points=None, pcd_path=r / "gone.ply"), ["gone.ply"]),
    "layout_path_missing": (FileNotFoundError, lambda r: SceneRecord("room7", points=POINTS,
                                                                     layout_path=r / "gone.txt").load(), ["gone.txt"]),
    "layout_wrong_type": (TypeError, lambda r: _load(layout={"walls": []}), ["room7", "layout", "dict"]),
    "layout_malformed_line": (LayoutParseError, lambda r: _load(layout=ROOM + "\nbbox_1=Bbox(chair,1,1)"),
                              ["room7", ":3", "bbox needs 8 values"]),
    "layout_nan_line": (LayoutParseError, lambda r: _load(layout="wall_0=Wall(0,0,0,nan,0,0,2,0.1)"),
                        ["room7", ":1", "wall.bx"]),
    "layout_file_negative_size": (LayoutParseError, lambda r: SceneRecord(
        "room7", points=POINTS, layout_path=Path(_write(r / "l.txt", "bbox_0=Bbox(c,1,1,1,0,-1,1,1)"))).load(),
        ["l.txt:1", "scale_x"]),
    "groups_wrong_length": (ValueError, lambda r: _load(groups=GROUPS[:4]), ["room7", "groups", f"({N},)"]),
    "groups_2d": (ValueError, lambda r: _load(groups=np.zeros((N, 2), dtype=int)), ["room7", "groups"]),
    "points_wrong_shape": (ValueError, lambda r: _load(points=np.zeros((5, 4))), ["room7", "points", "(N, 3)"]),
    "points_strings": (TypeError, lambda r: _load(points=np.array([["1", "2", "3"]])), ["room7", "points", "numeric"]),
    "points_bool": (TypeError, lambda r: _load(points=np.ones((3, 3), dtype=bool)), ["room7", "points", "bool"]),
    "colors_wrong_shape": (ValueError, lambda r: _load(colors=np.zeros((2, 3))), ["room7", "colors", f"({N}, 3)"]),
    "labels_file_wrong_length": (ValueError, lambda r: _load(labels_path=Path(_npy(r / "g.npy", GROUPS[:2]))),
                                 ["g.npy", f"2 labels for {N} points"]),
    "folder_missing": (FileNotFoundError, lambda r: records_from_folder(r / "nope"), ["nope", "does not exist"]),
    "folder_is_file": (NotADirectoryError, lambda r: records_from_folder(_write(r / "f.txt", "x")), ["f.txt"]),
    "folder_without_ply": (FileNotFoundError, lambda r: records_from_folder(_mkdir(r / "empty")), ["no PLY", "pcd"]),
    "folder_layout_missing": (FileNotFoundError, lambda r: records_from_folder(_folder(r, layouts=False)),
                              ["s0 (layout)", "s1 (layout)"]),
    "split_csv_missing": (FileNotFoundError, lambda r: records_from_folder(_folder(r), split="train"),
                          ["split.csv", "'train'"]),
    "split_csv_no_column": (ValueError, lambda r: records_from_folder(_folder(r, "id,part\ns0,train\n"), split="train"),
                            ["split.csv", "'scene_id'"]),
    "split_unknown": (ValueError, lambda r: records_from_folder(_folder(r, "scene_id,split\ns0,train\n"), split="tset"),
                      ["split.csv", "'tset'"]),
    "split_id_escapes": (ValueError, lambda r: records_from_folder(_folder(r, "scene_id,split\n../s0,train\n"),
                                                                   split="train"), ["row 2", "'../s0'"]),
    "split_listed_ply_missing": (FileNotFoundError, lambda r: records_from_folder(
        _folder(r, "scene_id,split\ns0,train\ns9,train\n"), split="train"), ["s9 (pcd)"]),
}


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def _npy(path: Path, arr) -> str:
    np.save(path, arr)
    return str(path)


def _mkdir(path: Path) -> Path:
    path.mkdir()
    return path


@pytest.mark.parametrize("case", rows(RECORDS))
def test_record_bad_input(tmp_path, case):
    exc_type, call, names = case
    assert_raises_naming(exc_type, call, *names, args=(tmp_path,))


def _dataset(tokenizer, records=None, **kw):
    return LayoutDataset([_rec()] if records is None else records, tokenizer, **kw)


LAYOUT_DATASET = {
    "code_source_unknown": (ValueError, lambda t: _dataset(t, code_source="gt"), ["code_source", "'gt'"]),
    "records_wrong_type": (TypeError, lambda t: _dataset(t, records=[{"points": POINTS}]), ["records[0]", "dict"]),
    "intensity_above_one": (ValueError, lambda t: _dataset(t, intensity=2.0), ["intensity", "2.0"]),
    "num_bins_zero": (ValueError, lambda t: _dataset(t, num_bins=0), ["num_bins"]),
    "max_length_zero": (ValueError, lambda t: _dataset(t, max_length=0), ["max_length"]),
    "control_not_callable": (TypeError, lambda t: _dataset(t, control=3), ["control", "int"]),
    "labels_source_without_groups": (ValueError, lambda t: _dataset(t, code_source="labels")[0],
                                     ["room7", "code_source='labels'"]),
    "callable_source_wrong_shape": (ValueError, lambda t: _dataset(t, code_source=lambda p, lay: np.zeros(2))[0],
                                    ["room7", "code_source", f"({N},)"]),
    "sample_too_long": (ValueError, lambda t: _dataset(t, max_length=5)[0], ["room7", "max_length 5"]),
}


@pytest.mark.parametrize("case", rows(LAYOUT_DATASET))
def test_layout_dataset_bad_input(tokenizer, case):
    exc_type, call, names = case
    assert_raises_naming(exc_type, call, *names, args=(tokenizer,))


# -- collators and the in-memory dataset -------------------------------------------------------------------
ROWS9 = np.random.default_rng(1).random((5, 9)).astype(np.float32)


def _sample(**kw):
    s = {"point_cloud": ROWS9, "answer": "wall_0=Wall(0,0,0,1,0,0,1,0)"}
    s.update(kw)
    return s


def _feature(n=4, labels=None, width=9, points=3):
    return {"input_ids": list(range(n)), "labels": list(range(n)) if labels is None else labels,
            "point_clouds": torch.zeros(points, width)}


TRAIN_DATA = {
    "sample_not_a_dict": (TypeError, lambda t: InMemorySceneDataset([["rows", "answer"]], t), ["sample 0", "list"]),
    "sample_missing_answer": (ValueError, lambda t: InMemorySceneDataset([{"point_cloud": ROWS9}], t),
                              ["sample 0", "'answer'"]),
    "answer_not_str": (ValueError, lambda t: InMemorySceneDataset([_sample(answer=3)], t), ["sample 0", "int"]),
    "point_cloud_width_7": (ValueError, lambda t: InMemorySceneDataset([_sample(point_cloud=np.zeros((4, 7)))], t),
                            ["sample 0", "(N, 9) or (N, 12)", "(4, 7)"]),
    "point_cloud_int_dtype": (TypeError, lambda t: InMemorySceneDataset(
        [_sample(point_cloud=np.ones((4, 9), dtype=np.int64))], t), ["sample 0", "int64"]),
    "point_cloud_nan_row": (ValueError, lambda t: InMemorySceneDataset(
        [_sample(), _sample(point_cloud=np.where(np.arange(5)[:, None] == 2, np.nan, ROWS9))], t),
        ["sample 1", "1 of 5", "row 2"]),
    "point_cloud_nan_code_only": (ValueError, lambda t: InMemorySceneDataset(
        [_sample(point_cloud=np.concatenate([ROWS9, np.full((5, 3), np.nan)], 1))], t), ["sample 0", "5 of 5"]),
    "point_cloud_empty": (ValueError, lambda t: InMemorySceneDataset([_sample(point_cloud=np.zeros((0, 9)))], t),
                          ["sample 0", "0 rows"]),
    "point_cloud_strings": (TypeError, lambda t: InMemorySceneDataset([_sample(point_cloud="rows")], t),
                            ["sample 0", "point_cloud"]),
    "mixed_widths": (ValueError, lambda t: InMemorySceneDataset(
        [_sample(), _sample(point_cloud=np.zeros((3, 12), dtype=np.float32))], t), ["[9, 12]"]),
    "detect_type_unknown": (ValueError, lambda t: InMemorySceneDataset([_sample(detect_type="rooms")], t),
                            ["detect_type", "'rooms'"]),
    "prompt_longer_than_max_length": (ValueError, lambda t: encode_sample(t, "x", max_length=3), ["max_length is 3"]),
    "minimal_collator_pad_none": (ValueError, lambda t: MinimalSceneCollator(None), ["pad_token"]),
    "minimal_collator_empty": (ValueError, lambda t: MinimalSceneCollator(0)([]), ["empty"]),
    "minimal_collator_missing_key": (ValueError, lambda t: MinimalSceneCollator(0)([{"input_ids": [1]}]),
                                     ["feature 0", "'labels'"]),
    "minimal_collator_labels_length": (ValueError, lambda t: MinimalSceneCollator(0)([_feature(labels=[1])]),
                                       ["feature 0", "1 labels for 4"]),
    "minimal_collator_widths": (ValueError, lambda t: MinimalSceneCollator(0)([_feature(), _feature(width=12)]),
                                ["[9, 12]"]),
    "collator_pad_none": (ValueError, lambda t: PointCloudCollator(None), ["pad_token_id"]),
    "collator_empty": (ValueError, lambda t: PointCloudCollator(0)([]), ["empty"]),
    "collator_widths": (ValueError, lambda t: PointCloudCollator(0)([
        {"input_ids": torch.zeros(2, dtype=torch.long), "attention_mask": torch.ones(2), "labels": torch.zeros(2),
         "point_clouds": torch.zeros(3, w)} for w in (9, 12)]), ["widths [9, 12]"]),
}


@pytest.mark.parametrize("case", rows(TRAIN_DATA))
def test_train_data_bad_input(tokenizer, case):
    exc_type, call, names = case
    assert_raises_naming(exc_type, call, *names, args=(tokenizer,))


# -- synth and bench command arguments --------------------------------------------------------------------------
SYNTH = {
    "scenes_zero": (["--scenes", "0"], ["spatiallm-rgbb synth: error:", "--scenes", "0"]),
    "scenes_negative": (["--scenes", "-3"], ["spatiallm-rgbb synth: error:", "--scenes", "-3"]),
    "scenes_not_int": (["--scenes", "many"], ["--scenes", "'many'"]),
    "seed_negative": (["--seed", "-1"], ["spatiallm-rgbb synth: error:", "--seed", "-1"]),
    "split_not_summing_to_one": (["--split", "0.5", "0.5", "0.5"], ["--split 0.5 0.5 0.5", "summing to 1"]),
    "split_negative": (["--split", "-0.5", "1.0", "0.5"], ["spatiallm-rgbb synth: error:", "--split"]),
    "split_two_values": (["--split", "0.5", "0.5"], ["--split"]),
    "density_zero": (["--points-per-m2", "0"], ["spatiallm-rgbb synth: error: --points_per_m2", "positive"]),
    "density_negative": (["--points-per-m2", "-5"], ["points_per_m2"]),
    "density_nan": (["--points-per-m2", "nan"], ["points_per_m2"]),
    "density_inf": (["--points_per_m2", "inf"], ["points_per_m2", "finite"]),
}


@pytest.mark.parametrize("case", rows(SYNTH))
def test_synth_command_bad_input(tmp_path, case):
    extra, names = case
    assert_command_error([str(tmp_path / "out"), "--tiny", *extra], *names, main=synth_main)


def test_synth_refuses_a_file_as_output_folder(tmp_path):
    out = tmp_path / "a_file"
    out.write_text("not a folder")
    assert_command_error([str(out), "--tiny", "--scenes", "1"], "a_file", "existing file", main=synth_main)
    assert out.read_text() == "not a folder"


def test_synth_refuses_existing_dataset_without_overwrite(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "metadata.csv").write_text("scene_id\n")
    assert_command_error([str(out), "--tiny", "--scenes", "1"], "spatiallm-rgbb synth: error:",
                         "already holds a dataset", "metadata.csv", "--overwrite", main=synth_main)


BENCH = {
    "scenes_zero": (["--scenes", "0"], ["n_scenes", "0"]),
    "steps_zero": (["--steps", "0"], ["steps"]),
    "pretrain_steps_negative": (["--pretrain-steps", "-1"], ["pretrain_steps", "-1"]),
    "batch_size_zero": (["--batch-size", "0"], ["batch_size"]),
    "num_bins_zero": (["--num-bins", "0"], ["num_bins"]),
    "jobs_zero": (["--jobs", "0"], ["jobs"]),
    "threads_zero": (["--threads", "0"], ["threads"]),
    "lr_zero": (["--lr", "0"], ["learning_rate", "> 0"]),
    "lr_negative": (["--lr", "-0.001"], ["learning_rate"]),
    "lr_nan": (["--lr", "nan"], ["learning_rate", "nan"]),
    "seeds_duplicate": (["--seeds", "1", "1"], ["seeds", "duplicates"]),
    "variant_unknown": (["--variants", "turbo"], ["--variants", "'turbo'"]),
    "steps_not_int": (["--steps", "ten"], ["--steps", "'ten'"]),
}


@pytest.mark.parametrize("case", rows(BENCH))
def test_bench_command_bad_input(tmp_path, case):
    extra, names = case
    res = assert_command_error(["bench", "--quick", "--out", str(tmp_path / "b"), *extra], *names)
    assert not (tmp_path / "b").exists()  # refused before any work
