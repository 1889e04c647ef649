"""Controllability metrics over an intensity sweep, from folders on disk, with known answers."""

import pytest

from spatiallm_rgbb.eval import evaluate_controllability

TARGET = "bbox_0=Bbox(bed,2.0,2.0,0.3,0.0,2.0,1.6,0.6)"
OTHER = "bbox_1=Bbox(nightstand,3.5,1.0,0.3,0.0,0.5,0.5,0.6)"
FAR = "bbox_2=Bbox(chair,8.0,8.0,0.45,0.0,0.5,0.5,0.9)"
SHIFTED = "bbox_0=Bbox(bed,2.0,3.5,0.3,0.0,2.0,1.6,0.6)"  # no overlap with the target


def write(folder, files):
    folder.mkdir(parents=True, exist_ok=True)
    for sid, lines in files.items():
        (folder / f"{sid}.txt").write_text("\n".join(lines))


@pytest.fixture
def sweep(tmp_path):
    write(tmp_path / "targets", {"s1": [TARGET], "s2": [TARGET]})
    write(tmp_path / "gt", {"s1": [TARGET, OTHER], "s2": [TARGET, OTHER]})
    write(tmp_path / "pred" / "1", {"s1": [TARGET], "s2": [TARGET]})
    write(tmp_path / "pred" / "0.5", {"s1": [TARGET, OTHER, FAR], "s2": [SHIFTED]})
    write(tmp_path / "pred" / "0.25", {"s1": [FAR]})  # s2 missing
    return tmp_path


def test_sweep_known_answers(sweep):
    res = evaluate_controllability(str(sweep / "pred"), str(sweep / "targets"), intensities=(1.0, 0.5, 0.25))
    full, half, low = (res["per_intensity"][k] for k in ("1", "0.5", "0.25"))
    assert (full["hit_rate"], full["success_rate"], full["fp_per_scene"], full["precision"]) == (1.0, 1.0, 0.0, 1.0)
    assert half["hit_rate"] == 0.5 and half["success_rate"] == 0.0
    assert half["fp_per_scene"] == 1.5  # s1: 2 non-target boxes, s2: 1 wrong box
    assert half["delta_fp"] == 1.5 and half["precision"] == 0.25 and half["precision_drop"] == 0.75
    assert low["missing_predictions"] == ["s2"] and low["hit_rate"] == 0.0 and low["precision"] == 0.0
    assert res["scene_ids"] == ["s1", "s2"] and res["intensities"] == ["1", "0.5", "0.25"]


def test_full_gt_counts_real_objects_as_true_positives(sweep):
    res = evaluate_controllability(str(sweep / "pred"), str(sweep / "targets"), intensities=(1.0, 0.5), gt_dir=str(sweep / "gt"))
    half = res["per_intensity"]["0.5"]
    assert half["fp_per_scene"] == 1.0  # s1: only the far chair; s2: the shifted bed
    assert half["precision"] == 0.5 and res["settings"]["full_gt"] is True


def test_any_class_hit_and_reference_missing(sweep, tmp_path):
    write(tmp_path / "p2" / "0.75", {"s1": ["bbox_0=Bbox(sofa,2.0,2.0,0.3,0.0,2.0,1.6,0.6)"], "s2": []})
    kw = dict(intensities=(0.75,))
    strict = evaluate_controllability(str(tmp_path / "p2"), str(sweep / "targets"), **kw)
    loose = evaluate_controllability(str(tmp_path / "p2"), str(sweep / "targets"), same_class=False, **kw)
    assert strict["per_intensity"]["0.75"]["hit_rate"] == 0.0
    assert loose["per_intensity"]["0.75"]["hit_rate"] == 0.5
    assert loose["per_intensity"]["0.75"]["delta_fp"] is None  # no 1.0 reference in the sweep


def test_bad_inputs_are_clear(sweep):
    with pytest.raises(FileNotFoundError, match="intensity 0.75"):
        evaluate_controllability(str(sweep / "pred"), str(sweep / "targets"), intensities=(0.75,))
    write(sweep / "badtargets", {"s1": [TARGET, OTHER]})
    with pytest.raises(ValueError, match="exactly one"):
        evaluate_controllability(str(sweep / "pred"), str(sweep / "badtargets"), intensities=(1.0,))
    with pytest.raises(ValueError, match="no folder for intensities"):
        evaluate_controllability({1.0: str(sweep / "pred" / "1")}, str(sweep / "targets"), intensities=(1.0, 0.5))
