"""Bad-input table: ``eval`` / ``control-eval`` commands, the evaluation API and the layout text parser.

Each command row asserts exit code 2, one ``error:`` line naming the bad argument / file / value and no
traceback (:mod:`bad_inputs_util`); each API row the exception type and that its message names the bad thing;
each malformed-line row that the evaluation still runs, reports the line with file and line number and does not
count it (the silent-wrong cases of issue #10: negative sizes scored F1 1.0, a NaN never matched or crashed).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from bad_inputs_util import assert_command_error, assert_raises_naming, rows, run_command

from spatiallm_rgbb.eval import evaluate, evaluate_controllability, run_evaluation
from spatiallm_rgbb.layout import Bbox, Door, Layout, LayoutParseError, Wall, parse_layout

WALLS = [
    "wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,0.2)",
    "wall_1=Wall(4.0,0.0,0.0,4.0,3.0,0.0,2.5,0.2)",
]
DOOR = "door_0=Door(wall_0,1.0,0.0,1.0,0.9,2.0)"
SOFA = "bbox_0=Bbox(sofa,2.0,1.5,0.4,0.0,2.0,0.9,0.8)"
TARGET = "bbox_0=Bbox(bed,2.0,2.0,0.3,0.0,2.0,1.6,0.6)"


class Set:
    """A valid evaluation set under ``root``: test.csv, gt/, pred/, and a control sweep."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.gt, self.pred = root / "gt", root / "pred"
        for folder in (self.gt, self.pred):
            folder.mkdir()
            for sid in ("a", "b"):
                (folder / f"{sid}.txt").write_text("\n".join(WALLS + [DOOR, SOFA]))
        self.csv = root / "test.csv"
        self.csv.write_text("id,pcd,layout\na,p,l\nb,p,l\n")
        self.targets = root / "targets"
        self.targets.mkdir()
        (self.targets / "s1.txt").write_text(TARGET)
        self.sweep = root / "sweep"
        for s in ("1", "0.5"):
            (self.sweep / s).mkdir(parents=True)
            (self.sweep / s / "s1.txt").write_text(TARGET)

    def eval_argv(self, **over: str) -> list[str]:
        args = {"--metadata": str(self.csv), "--gt_dir": str(self.gt), "--pred_dir": str(self.pred)}
        args.update(over)
        out = ["eval", "--quiet"]
        for k, v in args.items():
            if v is not None:
                out += [k, v]
        return out

    def control_argv(self, *extra: str, **over: str) -> list[str]:
        args = {"--pred_root": str(self.sweep), "--target_dir": str(self.targets)}
        args.update(over)
        out = ["control-eval", "--intensities", "1", "0.5"]
        for k, v in args.items():
            out += [k, v]
        return out + list(extra)


@pytest.fixture
def ev(tmp_path) -> Set:
    return Set(tmp_path)


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def _bytes(path: Path, data: bytes) -> str:
    path.write_bytes(data)
    return str(path)


# -- eval command: (set) -> (argv, names the error line must contain) ----------------------------------------
EVAL_COMMAND = {
    "pred_dir_missing": lambda s: (s.eval_argv(**{"--pred_dir": str(s.root / "nope")}), ["pred_dir", "nope"]),
    "gt_dir_missing": lambda s: (s.eval_argv(**{"--gt_dir": str(s.root / "nope")}), ["gt_dir", "nope"]),
    "metadata_missing": lambda s: (s.eval_argv(**{"--metadata": str(s.root / "x.csv")}), ["metadata", "x.csv"]),
    "pred_dir_is_file": lambda s: (s.eval_argv(**{"--pred_dir": str(s.csv)}), ["pred_dir", "not a folder"]),
    "gt_dir_is_file": lambda s: (s.eval_argv(**{"--gt_dir": str(s.csv)}), ["gt_dir", "not a folder"]),
    "metadata_is_folder": lambda s: (s.eval_argv(**{"--metadata": str(s.gt)}), ["metadata", "not a file"]),
    "metadata_not_utf8": lambda s: (
        s.eval_argv(**{"--metadata": _bytes(s.root / "m.csv", b"id\n\xff\xfe\x00bad\n")}), ["m.csv", "UTF-8"]),
    "metadata_no_id_column": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "scene,pcd\na,p\n")}), ["m.csv", "'id' column"]),
    "metadata_no_rows": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id,pcd\n")}), ["m.csv", "no scenes"]),
    "metadata_empty_id": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id,pcd\na,p\n ,p\n")}), ["row 3", "empty scene id"]),
    "metadata_id_escapes_gt_dir": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id\na\n../../x\n")}), ["'../../x'", "outside"]),
    "metadata_id_absolute": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id\n/etc/passwd\n")}), ["/etc/passwd", "outside"]),
    "metadata_id_dotdot_into_sibling": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id\n../pred/a\n")}), ["'../pred/a'", "outside"]),
    "metadata_id_without_gt_file": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id\na\nzzz\n")}), ["ground-truth", "zzz"]),
    "pred_dir_without_any_prediction": lambda s: (
        s.eval_argv(**{"--pred_dir": str(s.targets)}), ["pred_dir", "no prediction file"]),
    "json_into_missing_folder": lambda s: (
        s.eval_argv(**{"--json": str(s.root / "no" / "r.json")}), ["--json", "does not exist"]),
    "json_is_a_folder": lambda s: (s.eval_argv(**{"--json": str(s.gt)}), ["--json", "is a folder"]),
    "plot_dir_parent_missing": lambda s: (
        s.eval_argv(**{"--plot_dir": str(s.root / "no" / "plots")}), ["--plot_dir", "does not exist"]),
    "plot_dir_is_a_file": lambda s: (s.eval_argv(**{"--plot_dir": str(s.csv)}), ["--plot_dir", "not a folder"]),
    "label_mapping_missing": lambda s: (
        s.eval_argv(**{"--label_mapping": str(s.root / "map.tsv")}), ["label mapping", "map.tsv"]),
    "label_mapping_no_column": lambda s: (
        s.eval_argv(**{"--label_mapping": _write(s.root / "map.tsv", "a\tb\nsofa\tsofa\n")}),
        ["map.tsv", "'spatiallm59'"]),
    "label_mapping_not_utf8": lambda s: (
        s.eval_argv(**{"--label_mapping": _bytes(s.root / "map.tsv", b"\xff\xfe\xfa")}), ["map.tsv", "UTF-8"]),
    "box_classes_collide_with_wall": lambda s: (s.eval_argv() + ["--box_classes", "wall", "sofa"], ["wall"]),
    "num_points_not_a_number": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id,num_points\na,many\nb,3\n")}),
        ["row 2", "num_points", "'many'"]),
    "num_points_negative": lambda s: (
        s.eval_argv(**{"--metadata": _write(s.root / "m.csv", "id,num_points\na,-4\nb,3\n")}), ["row 2", "negative"]),
    "gt_file_not_utf8": lambda s: (
        [_bytes(s.gt / "a.txt", b"wall_0=Wall(\xff\xfe)")] and s.eval_argv(), ["a.txt", "UTF-8"]),
    "gt_file_is_a_folder": lambda s: (
        [(s.gt / "a.txt").unlink(), (s.gt / "a.txt").mkdir()] and s.eval_argv(), ["a.txt", "folder"]),
    "argparse_missing_metadata": lambda s: (["eval", "--gt_dir", str(s.gt), "--pred_dir", str(s.pred)], ["--metadata"]),
    "argparse_unknown_flag": lambda s: (s.eval_argv() + ["--threshold", "0.3"], ["--threshold"]),
}


@pytest.mark.parametrize("case", rows(EVAL_COMMAND))
def test_eval_command_bad_input(ev, case):
    argv, names = case(ev)
    res = assert_command_error(argv, *names)
    assert "Evaluated" not in res.stdout  # refused before the work


def test_eval_json_checked_before_the_work_and_written_atomically(ev):
    out = ev.root / "r.json"
    out.write_text('{"old": true}')
    res = run_command(ev.eval_argv(**{"--json": str(out)}))
    assert res.code == 0, res.stderr
    assert json.loads(out.read_text())["num_scenes"] == 2
    assert not [p for p in ev.root.iterdir() if p.name.startswith(".rgbb-tmp")]  # no temp file left


# -- control-eval command --------------------------------------------------------------------------------------
CONTROL_COMMAND = {
    "iou_5": lambda s: (s.control_argv(**{"--iou": "5"}), ["--iou", "(0, 1]"]),
    "iou_0": lambda s: (s.control_argv(**{"--iou": "0"}), ["--iou", "(0, 1]"]),
    "iou_negative": lambda s: (s.control_argv(**{"--iou": "-0.25"}), ["--iou", "(0, 1]"]),
    "iou_nan": lambda s: (s.control_argv(**{"--iou": "nan"}), ["--iou", "(0, 1]"]),
    "iou_inf": lambda s: (s.control_argv(**{"--iou": "inf"}), ["--iou", "(0, 1]"]),
    "iou_not_a_number": lambda s: (s.control_argv(**{"--iou": "high"}), ["--iou", "'high'"]),
    "pred_root_missing": lambda s: (s.control_argv(**{"--pred_root": str(s.root / "nope")}), ["pred_root", "nope"]),
    "target_dir_missing": lambda s: (s.control_argv(**{"--target_dir": str(s.root / "nope")}), ["target_dir", "nope"]),
    "gt_dir_missing": lambda s: (s.control_argv(**{"--gt_dir": str(s.root / "nope")}), ["gt_dir", "nope"]),
    "intensity_folder_missing": lambda s: (
        s.control_argv() + ["--intensities", "1", "0.25"], ["intensity 0.25", "sweep"]),
    "intensity_nan": lambda s: (s.control_argv() + ["--intensities", "1", "nan"], ["intensities", "nan"]),
    "reference_inf": lambda s: (s.control_argv(**{"--reference": "inf"}), ["reference", "inf"]),
    "json_into_missing_folder": lambda s: (
        s.control_argv(**{"--json": str(s.root / "no" / "c.json")}), ["--json", "does not exist"]),
    "plot_into_missing_folder": lambda s: (
        s.control_argv(**{"--plot": str(s.root / "no" / "c.png")}), ["--plot", "does not exist"]),
    "target_with_two_boxes": lambda s: (
        [_write(s.targets / "s1.txt", TARGET + "\n" + SOFA)] and s.control_argv(), ["s1.txt", "exactly one"]),
    "target_box_negative_scale": lambda s: (
        [_write(s.targets / "s1.txt", "bbox_0=Bbox(bed,2,2,0.3,0,-2,1.6,0.6)")] and s.control_argv(),
        ["s1.txt", "exactly one"]),
    "target_dir_empty": lambda s: (
        [(s.targets / "s1.txt").unlink()] and s.control_argv(), ["no target files"]),
    "gt_file_missing": lambda s: (
        [(s.root / "gt2").mkdir()] and s.control_argv(**{"--gt_dir": str(s.root / "gt2")}), ["ground-truth", "s1.txt"]),
    "argparse_missing_target_dir": lambda s: (["control-eval", "--pred_root", str(s.sweep)], ["--target_dir"]),
}


@pytest.mark.parametrize("case", rows(CONTROL_COMMAND))
def test_control_eval_command_bad_input(ev, case):
    argv, names = case(ev)
    res = assert_command_error(argv, *names)
    assert "Hit-rate" not in res.stdout


# -- evaluation API --------------------------------------------------------------------------------------------
def _ids(s: Set, ids: list) -> object:
    return run_evaluation(ids, str(s.gt), str(s.pred))


EVAL_API = {
    "threshold_zero": (ValueError, lambda s: run_evaluation(["a"], str(s.gt), str(s.pred), thresholds=[0.0]),
                       ["thresholds", "(0, 1]"]),
    "threshold_above_one": (ValueError, lambda s: run_evaluation(["a"], str(s.gt), str(s.pred), thresholds=[0.25, 1.5]),
                            ["thresholds", "1.5"]),
    "threshold_nan": (ValueError, lambda s: run_evaluation(["a"], str(s.gt), str(s.pred), thresholds=[math.nan]),
                      ["thresholds", "nan"]),
    "thresholds_empty": (ValueError, lambda s: run_evaluation(["a"], str(s.gt), str(s.pred), thresholds=[]),
                         ["at least one"]),
    "thresholds_string": (ValueError, lambda s: run_evaluation(["a"], str(s.gt), str(s.pred), thresholds="0.5"),
                          ["thresholds", "'0.5'"]),
    "scene_ids_single_string": (TypeError, lambda s: _ids(s, "ab"), ["scene_ids", "'ab'"]),
    "box_classes_single_string": (TypeError, lambda s: run_evaluation(["a"], str(s.gt), str(s.pred), box_classes="sofa"),
                                  ["box_classes", "'sofa'"]),
    "scene_ids_empty": (ValueError, lambda s: _ids(s, []), ["no scenes"]),
    "scene_id_escapes": (ValueError, lambda s: _ids(s, ["a", "../x"]), ["'../x'", "outside"]),
    "scene_id_nul": (ValueError, lambda s: _ids(s, ["a\x00b"]), ["not a usable file name"]),
    "pred_dir_missing": (FileNotFoundError, lambda s: run_evaluation(["a"], str(s.gt), str(s.root / "p")),
                         ["pred_dir", "does not exist"]),
    "evaluate_metadata_missing": (FileNotFoundError, lambda s: evaluate(str(s.root / "t.csv"), str(s.gt), str(s.pred)),
                                  ["metadata CSV", "t.csv"]),
    "control_iou_5": (ValueError, lambda s: evaluate_controllability(str(s.sweep), str(s.targets), intensities=[1],
                                                                     iou_threshold=5), ["iou_threshold", "5"]),
    "control_intensities_empty": (ValueError, lambda s: evaluate_controllability(str(s.sweep), str(s.targets),
                                                                                 intensities=[]), ["intensities"]),
    "control_minimum_scale_negative": (ValueError, lambda s: evaluate_controllability(
        str(s.sweep), str(s.targets), intensities=[1], minimum_scale=-1), ["minimum_scale"]),
    "control_scene_id_escapes": (ValueError, lambda s: evaluate_controllability(
        str(s.sweep), str(s.targets), scene_ids=["../targets/s1"], intensities=[1]), ["outside"]),
    "control_pred_dirs_lacks_intensity": (ValueError, lambda s: evaluate_controllability(
        {1.0: str(s.sweep / "1")}, str(s.targets), intensities=[1, 0.5]), ["[0.5]"]),
    "control_pred_dirs_folder_missing": (FileNotFoundError, lambda s: evaluate_controllability(
        {1.0: str(s.root / "gone")}, str(s.targets), intensities=[1]), ["intensity 1", "gone"]),
}


@pytest.mark.parametrize("case", rows(EVAL_API))
def test_eval_api_bad_input(ev, case):
    exc_type, call, names = case
    assert_raises_naming(exc_type, call, *names, args=(ev,))


# -- malformed lines: reported with file and line, not counted, the evaluation goes on -----------------------
BAD_LINES = {
    "bbox_negative_scale": ("bbox_0=Bbox(sofa,2.0,1.5,0.4,0.0,-2.0,0.9,0.8)", "scale_x", "sofa"),
    "bbox_all_negative_scales": ("bbox_0=Bbox(sofa,2.0,1.5,0.4,0.0,-2.0,-0.9,-0.8)", "scale_x", "sofa"),
    "bbox_nan_position": ("bbox_0=Bbox(sofa,nan,1.5,0.4,0.0,2.0,0.9,0.8)", "position_x", "sofa"),
    "bbox_nan_angle": ("bbox_0=Bbox(sofa,2.0,1.5,0.4,nan,2.0,0.9,0.8)", "angle_z", "sofa"),
    "bbox_inf_scale": ("bbox_0=Bbox(sofa,2.0,1.5,0.4,0.0,inf,0.9,0.8)", "scale_x", "sofa"),
    "bbox_overflow_to_inf": ("bbox_0=Bbox(sofa,2.0,1.5,1e999,0.0,2.0,0.9,0.8)", "position_z", "sofa"),
    "wall_nan": ("wall_0=Wall(nan,0.0,0.0,4.0,0.0,0.0,2.5,0.2)", "wall.ax", "wall"),
    "wall_negative_height": ("wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,-2.5,0.2)", "height", "wall"),
    "wall_negative_thickness": ("wall_0=Wall(0.0,0.0,0.0,4.0,0.0,0.0,2.5,-0.2)", "thickness", "wall"),
    "door_negative_width": ("door_0=Door(wall_0,1.0,0.0,1.0,-0.9,2.0)", "width", "door"),
    "door_inf_height": ("door_0=Door(wall_0,1.0,0.0,1.0,0.9,inf)", "door.height", "door"),
}


@pytest.mark.parametrize("side", ["pred", "gt"])
@pytest.mark.parametrize("case", rows(BAD_LINES))
def test_malformed_line_reported_not_counted(ev, case, side):
    line, field_name, cls = case
    valid = {"sofa": SOFA, "wall": WALLS[0], "door": DOOR}[cls]
    lines = [line if x == valid else x for x in WALLS + [DOOR, SOFA]]
    if cls == "wall":  # the door sits on wall_0: drop it on both sides so only the wall is compared
        lines = [x for x in lines if not x.startswith("door")]
        for folder in (ev.gt, ev.pred):
            for sid in ("a", "b"):
                (folder / f"{sid}.txt").write_text("\n".join(WALLS + [SOFA]))
    target = (ev.pred if side == "pred" else ev.gt) / "a.txt"
    target.write_text("\n".join(lines))
    res = evaluate(str(ev.csv), str(ev.gt), str(ev.pred), verbose=False, box_classes=["sofa"])
    warns = [w for w in res["parse_warnings"] if w["file"] == str(target)]
    assert len(warns) == 1, res["parse_warnings"]
    assert warns[0]["line_number"] == lines.index(line) + 1 and field_name in warns[0]["reason"]
    per = res["per_class"][cls]
    assert per["num_pred" if side == "pred" else "num_gt"] == (1 if cls != "wall" else 3)  # scene b only / 2 + 1
    assert per["f1@0.25"] < 1.0  # the bad element neither matched nor became a perfect copy


# -- layout text parser API ------------------------------------------------------------------------------------
LAYOUT_API = {
    "text_not_str": (TypeError, lambda: parse_layout(b"wall_0=Wall(0,0,0,1,0,0,1,0)"), ["str", "bytes"]),
    "strict_nan": (LayoutParseError, lambda: parse_layout("bbox_0=Bbox(c,nan,0,0,0,1,1,1)", source="f.txt",
                                                          strict=True), ["f.txt:1", "position_x"]),
    "strict_negative_scale": (LayoutParseError, lambda: parse_layout(WALLS[0] + "\nbbox_0=Bbox(c,0,0,0,0,1,-1,1)",
                                                                     strict=True), [":2", "scale_y", ">= 0"]),
    "strict_too_few_values": (LayoutParseError, lambda: parse_layout("wall_0=Wall(0,0,0)", strict=True),
                              ["wall needs 8 values", "found 3"]),
    "strict_bad_label": (LayoutParseError, lambda: parse_layout("wallzero=Wall(0,0,0,1,0,0,1,0)", strict=True),
                         ["'wallzero'", "kind_id"]),
    "strict_unknown_kind": (LayoutParseError, lambda: parse_layout("roof_0=Roof(1,2)", strict=True), ["'roof'"]),
    "strict_door_unknown_wall": (LayoutParseError, lambda: parse_layout(DOOR, strict=True), ["wall_0", "earlier line"]),
    "strict_not_a_number": (LayoutParseError, lambda: parse_layout("wall_0=Wall(0,0,0,x,0,0,1,0)", strict=True),
                            ["wall.bx", "'x'"]),
    "from_file_missing": (FileNotFoundError, lambda: Layout.from_file("/nonexistent/l.txt"), ["l.txt"]),
    "wall_nan_field": (ValueError, lambda: Wall(0, 0, 0, 0, float("nan"), 0, 0, 1, 0), ["wall.bx", "finite"]),
    "wall_bool_field": (TypeError, lambda: Wall(0, 0, 0, 0, True, 0, 0, 1, 0), ["wall.bx", "bool"]),
    "wall_negative_height": (ValueError, lambda: Wall(0, 0, 0, 0, 1, 0, 0, -1, 0), ["wall_0.height", ">= 0"]),
    "door_negative_width": (ValueError, lambda: Door(3, 0, 1, 0, 1, -0.5, 2), ["door_3.width"]),
    "bbox_inf_scale": (ValueError, lambda: Bbox(0, "c", 0, 0, 0, 0, math.inf, 1, 1), ["bbox.scale_x"]),
    "bbox_class_not_str": (TypeError, lambda: Bbox(0, 5, 0, 0, 0, 0, 1, 1, 1), ["class_name", "int"]),
    "bbox_id_not_integer": (ValueError, lambda: Bbox(1.5, "c", 0, 0, 0, 0, 1, 1, 1), ["bbox.id", "1.5"]),
    "bbox_field_wrong_type": (TypeError, lambda: Bbox(0, "c", [1], 0, 0, 0, 1, 1, 1), ["bbox.position_x", "list"]),
    "translate_nan_offset": (ValueError, lambda: Layout.from_text(WALLS[0]).translate([0, math.nan, 0]),
                             ["offset", "finite"]),
    "translate_wrong_length": (ValueError, lambda: Layout.from_text(WALLS[0]).translate([1, 2]), ["3 values"]),
    "discretize_bad_bins": (ValueError, lambda: Layout.from_text(WALLS[0]).discretize(0), ["num_bins"]),
}


@pytest.mark.parametrize("case", rows(LAYOUT_API))
def test_layout_api_bad_input(case):
    exc_type, call, names = case
    assert_raises_naming(exc_type, call, *names)


def test_layout_file_not_utf8_names_file(tmp_path):
    path = _bytes(tmp_path / "l.txt", b"wall_0=Wall(\xff)")
    err = assert_raises_naming(LayoutParseError, Layout.from_file, "l.txt", "UTF-8", args=(path,))
    assert isinstance(err, ValueError)



@pytest.mark.slow  # a fresh interpreter imports torch and transformers (~13 s CPU)
def test_real_process_missing_pred_dir_exit_2_one_line(ev):
    """The same contract through a fresh interpreter running the console entry point (not only in-process)."""
    assert_command_error(ev.eval_argv(**{"--pred_dir": str(ev.root / "nope")}), "pred_dir", "nope", subprocess=True)


@pytest.mark.slow  # a fresh interpreter imports torch and transformers (~13 s CPU)
def test_closed_stdout_exits_quietly_after_writing_the_files(ev):
    """``spatiallm-rgbb eval ... | head``: the reader goes away; the JSON and the plot are written, nothing on stderr,
    exit code 141 (128 + SIGPIPE, as Unix tools report it)."""
    import os
    import subprocess
    import sys

    out_json, plot_dir = ev.root / "r.json", ev.root / "plots"
    argv = [a for a in ev.eval_argv(**{"--json": str(out_json), "--plot_dir": str(plot_dir)}) if a != "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from spatiallm_rgbb.cli import main; sys.exit(main())", *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )
    proc.stdout.close()  # like `| head` that has read what it wanted
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 141, err
    assert "Traceback" not in err and "error" not in err.lower(), err
    assert json.loads(out_json.read_text())["num_scenes"] == 2
    assert (plot_dir / "f1_vs_iou.png").is_file()
