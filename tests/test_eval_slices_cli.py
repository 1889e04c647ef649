"""Failure slices, plots and the eval / control-eval subcommands."""

import argparse
import json

import pytest

from spatiallm_rgbb.eval import command, evaluate
from spatiallm_rgbb.eval.plots import plot_control_curve, plot_f1_vs_iou, plot_topdown
from spatiallm_rgbb.eval.slices import quartiles
from spatiallm_rgbb.layout import Layout

WALL = "wall_0=Wall(0.0,0.0,0.0,6.0,0.0,0.0,2.5,0.2)"


def door(i, x, width):
    return f"door_{i}=Door(wall_0,{x},0.0,1.0,{width},2.0)"


def chair(i, x):
    return f"bbox_{i}=Bbox(chair,{x},2.0,0.45,0.0,0.5,0.5,0.9)"


def write_set(root, gt, pred, points=None):
    for name, files in (("gt", gt), ("pred", pred)):
        (root / name).mkdir()
        for sid, lines in files.items():
            (root / name / f"{sid}.txt").write_text("\n".join(lines))
    header = "id,pcd,layout" + (",num_points" if points else "")
    rows = [header] + [f"{sid},p,l" + (f",{points[sid]}" if points else "") for sid in gt]
    (root / "test.csv").write_text("\n".join(rows) + "\n")
    return str(root / "test.csv"), str(root / "gt"), str(root / "pred")


def test_quartiles_linear():
    assert quartiles([1, 2, 3, 4, 5]) == (2.0, 4.0)
    assert quartiles([1, 1, 1, 9]) == (1.0, 3.0)
    with pytest.raises(ValueError):
        quartiles([])


@pytest.fixture
def sample(tmp_path):
    # scene a: 4 doors of widths 0.6/0.6/1.0/1.2 (only the wide ones predicted); 1 chair
    # scene b: no doors; 3 chairs (all predicted); scene c, d: 1 chair each, not predicted
    gt = {
        "a": [WALL, door(0, 1.0, 0.6), door(1, 2.0, 0.6), door(2, 3.5, 1.0), door(3, 5.0, 1.2), chair(0, 1.0)],
        "b": [WALL, chair(0, 1.0), chair(1, 2.0), chair(2, 3.0)],
        "c": [WALL, chair(0, 1.0)],
        "d": [WALL, chair(0, 1.0)],
    }
    pred = {
        "a": [WALL, door(2, 3.5, 1.0), door(3, 5.0, 1.2), chair(0, 1.0)],
        "b": [WALL, chair(0, 1.0), chair(1, 2.0), chair(2, 3.0)],
        "c": [WALL],
        "d": [WALL],
    }
    return write_set(tmp_path, gt, pred, points={"a": 800, "b": 5000, "c": 800, "d": 3000})


def test_slices_known_answers(sample):
    res = evaluate(*sample, verbose=False)
    thin = res["slices"]["thin_openings"]
    assert thin["q1_width_m"] == pytest.approx(0.6)  # widths 0.6, 0.6, 1.0, 1.2
    assert thin["per_class"]["door"]["num_gt"] == 2  # both 0.6 m doors: ties included
    assert thin["per_class"]["door"]["miss@0.25"] == 1.0
    assert thin["per_class"]["door"]["full_miss@0.25"] == 0.5
    assert thin["per_class"]["window"]["num_gt"] == 0 and thin["per_class"]["window"]["miss@0.25"] is None
    clutter = res["slices"]["cluttered"]
    assert clutter["q3_instances"] == 1.5 and clutter["scene_ids"] == ["b"]  # counts 1, 3, 1, 1
    assert clutter["per_class"]["chair"]["f1@0.25"] == 1.0
    assert res["per_class"]["chair"]["f1@0.25"] == 0.5  # full set: 1, 1, 0, 0
    low = res["slices"]["low_support"]
    assert low["q1_points"] == 800.0 and low["scene_ids"] == ["a", "c"]  # points 800, 5000, 800, 3000: ties in
    assert low["per_class"]["chair"]["f1@0.25"] == 0.5 and low["num_scenes"] == 2


def test_low_support_needs_counts(tmp_path):
    paths = write_set(tmp_path, {"a": [WALL]}, {"a": [WALL]})
    res = evaluate(*paths, verbose=False)
    assert "skipped" in res["slices"]["low_support"]
    res = evaluate(*paths, verbose=False, point_counts={"a": 10})
    assert res["slices"]["low_support"]["scene_ids"] == ["a"]


def is_png(path):
    with open(path, "rb") as fh:
        return fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_plots_write_pngs(sample, tmp_path):
    res = evaluate(*sample, verbose=False, thresholds=(0.1, 0.25, 0.5, 0.75))
    assert is_png(plot_f1_vs_iou(res, str(tmp_path / "f1.png")))
    gt = Layout.from_file(sample[1] + "/a.txt")
    pred = Layout.from_file(sample[2] + "/a.txt")
    assert is_png(plot_topdown(gt, pred, str(tmp_path / "top.png"), title="a"))
    control = {"per_intensity": {
        "1": {"intensity": 1.0, "hit_rate": 1.0, "success_rate": 0.8, "precision": 0.9, "delta_fp": 0.0},
        "0.5": {"intensity": 0.5, "hit_rate": 0.6, "success_rate": 0.3, "precision": None, "delta_fp": 1.2},
    }}
    assert is_png(plot_control_curve(control, str(tmp_path / "ctl.png")))
    with pytest.raises(ValueError, match="two thresholds"):
        plot_f1_vs_iou(evaluate(*sample, verbose=False, thresholds=(0.25,)), str(tmp_path / "x.png"))


def make_parser():
    parser = argparse.ArgumentParser(prog="spatiallm-rgbb")
    sub = parser.add_subparsers(dest="command", required=True)
    command.register(sub)
    command.register_controllability(sub)
    return parser


def test_eval_command_json_and_plot(sample, tmp_path, capsys):
    out_json = tmp_path / "r.json"
    args = make_parser().parse_args(
        ["eval", "--metadata", sample[0], "--gt_dir", sample[1], "--pred_dir", sample[2],
         "--json", str(out_json), "--plot_dir", str(tmp_path / "plots")]
    )
    assert args.func(args) == 0
    data = json.loads(out_json.read_text())
    assert data["per_class"]["door"]["f1@0.25"] == pytest.approx(2 / 3)
    assert "f1@0.05" in data["per_class"]["wall"]
    assert is_png(tmp_path / "plots" / "f1_vs_iou.png")
    assert "Layouts" in capsys.readouterr().out


def test_eval_command_bad_input_exit_code(tmp_path, capsys):
    args = make_parser().parse_args(
        ["eval", "--metadata", str(tmp_path / "none.csv"), "--gt_dir", "g", "--pred_dir", "p", "--corrected_distance"]
    )
    assert args.func(args) == 2
    assert "none.csv" in capsys.readouterr().err


def test_control_eval_command(tmp_path, capsys):
    target = "bbox_0=Bbox(bed,2.0,2.0,0.3,0.0,2.0,1.6,0.6)"
    for folder in ("t", "p/1", "p/0.5"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "t" / "s.txt").write_text(target)
    (tmp_path / "p" / "1" / "s.txt").write_text(target)
    (tmp_path / "p" / "0.5" / "s.txt").write_text("")
    args = make_parser().parse_args(
        ["control-eval", "--pred_root", str(tmp_path / "p"), "--target_dir", str(tmp_path / "t"),
         "--intensities", "1.0", "0.5", "--json", str(tmp_path / "c.json"), "--plot", str(tmp_path / "c.png")]
    )
    assert args.func(args) == 0
    data = json.loads((tmp_path / "c.json").read_text())
    assert data["per_intensity"]["0.5"]["hit_rate"] == 0.0 and data["per_intensity"]["1"]["hit_rate"] == 1.0
    assert is_png(tmp_path / "c.png")
    assert "Hit-rate" in capsys.readouterr().out
