"""The benchmark's calibration run (door reading over one long training run per arm): its measurements, its
resumption after an interruption, and its report section."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch

from spatiallm_rgbb.bench import BenchConfig
from spatiallm_rgbb.bench import calibrate
from spatiallm_rgbb.bench.calibrate import door_lines, eager_attention, preserved_rng, training_door_priors
from spatiallm_rgbb.data import SceneRecord
from spatiallm_rgbb.layout import Layout
from spatiallm_rgbb.models.reference import build_reference_host
from spatiallm_rgbb.models.tokenizer import build_layout_tokenizer

ANSWER = ("wall_0=Wall(10,10,0,50,10,0,25,2)\nwall_1=Wall(10,10,0,10,40,0,25,2)\n"
          "wall_2=Wall(50,10,0,50,40,0,25,2)\ndoor_0=Door(wall_2,50,31,10,9,20)\ndoor_1=Door(wall_0,20,10,10,8,20)")


def test_door_lines_find_each_wall_id_token_and_the_position_along_its_wall():
    tok = build_layout_tokenizer()
    lay = Layout.from_text(ANSWER)
    lines = door_lines(tok, ANSWER, lay)
    ids = tok(ANSWER, add_special_tokens=False)["input_ids"]
    assert [ln.wall for ln in lines] == [2, 0]
    for line, wall_id in zip(lines, ("2", "0")):
        assert tok.decode([ids[j] for j in line.id_tokens]) == wall_id
        assert tok.decode([ids[line.comma_token]]) == ","
        assert line.comma_token == line.id_tokens[-1] + 1
    assert lines[0].length_m == pytest.approx(30.0) and lines[0].along_m == pytest.approx(21.0)  # (50,31) on x = 50
    assert lines[1].length_m == pytest.approx(40.0) and lines[1].along_m == pytest.approx(10.0)
    assert door_lines(tok, ANSWER.split("\ndoor_0")[0], Layout.from_text(ANSWER.split("\ndoor_0")[0])) == []


def test_training_door_priors_are_the_majority_wall_and_the_mean_fraction():
    rec = lambda text: SceneRecord("s", np.zeros((1, 3)), np.zeros((1, 3)), Layout.from_text(text), np.zeros(1, int))
    two = rec(ANSWER)
    one = rec(ANSWER.split("\ndoor_1")[0])  # door on wall_2 only
    priors = training_door_priors([two, one], BenchConfig.quick("unused"))
    assert priors["wall_id"] == 2  # wall_2 holds 2 of the 3 doors
    assert priors["along_fraction"] == pytest.approx(np.mean([21 / 30, 10 / 40, 21 / 30]))
    assert priors["door_count"] in (1, 2) and priors["window_count"] == 0
    with pytest.raises(ValueError, match="doors"):
        training_door_priors([rec(ANSWER.split("\ndoor_0")[0])], BenchConfig.quick("unused"))


def test_eager_attention_returns_weights_and_restores_the_implementation():
    model, tok = build_reference_host("tiny", seed=0)
    before = model.config._attn_implementation
    ids = tok("<|point_start|><|point_pad|><|point_end|>wall", add_special_tokens=False, return_tensors="pt")["input_ids"]
    rows = torch.rand(1, 50, 9) * 3
    rows[..., :3] = rows[..., :3].floor()
    with torch.no_grad(), eager_attention(model):
        out = model(input_ids=ids, point_clouds=rows, output_attentions=True)
    assert model.config._attn_implementation == before
    assert out.attentions is not None and len(out.attentions) == model.config.num_hidden_layers
    att = out.attentions[0][0]
    assert torch.allclose(att.sum(-1), torch.ones(att.shape[:2]), atol=1e-5)  # rows of softmax weights
    assert torch.all(att.triu(1) == 0)  # causal


def test_preserved_rng_restores_every_generator():
    torch.manual_seed(1), np.random.seed(1), random.seed(1)
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(1), np.random.seed(1), random.seed(1)
    with preserved_rng():
        torch.rand(5), np.random.rand(5), random.random()
    got = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(got[0], expected[0]) and np.array_equal(got[1], expected[1]) and got[2] == expected[2]


def _cfg(tmp_path, **changes):
    base = dict(n_scenes=8, split=(0.75, 0.0, 0.25), max_test_scenes=2, pretrain_steps=0, target="arch",
                batch_size=2, warmup_steps=0, max_new_tokens=8, seeds=(0,), variants=(), calibrate=True,
                calibration_steps=2, calibration_every=1)
    base.update(changes)
    return BenchConfig.quick(str(tmp_path / "bench"), **base)


def test_calibration_resumes_after_an_interruption_and_is_reported(tmp_path, monkeypatch):
    from spatiallm_rgbb.bench.run import run_bench

    cfg = _cfg(tmp_path)
    real = calibrate.evaluate_step

    def interrupted(model, variant, step, *args, **kwargs):
        if step == 2:
            raise KeyboardInterrupt("stopped at step 2")
        return real(model, variant, step, *args, **kwargs)

    monkeypatch.setattr(calibrate, "evaluate_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_bench(cfg, log=lambda s: None)
    arm = tmp_path / "bench" / "calibration" / "raw"
    first = json.loads((arm / "curve.json").read_text())
    assert [e["step"] for e in first] == [0, 1]
    assert (arm / "trainer" / "checkpoint-1").is_dir() and not (arm / "calibration.json").exists()
    assert calibrate.load_calibration(cfg) is None  # not finished
    partial = calibrate.load_calibration(cfg, partial=True)
    assert partial["arms"]["raw"]["finished"] is False and [e["step"] for e in partial["arms"]["raw"]["curve"]] == [0, 1]
    from spatiallm_rgbb.bench.run import rebuild_report

    rebuild_report(cfg)  # --report_only shows what an unfinished run has so far
    assert "UNFINISHED: evaluated up to step 1 of 2" in (tmp_path / "bench" / "results.md").read_text()

    monkeypatch.setattr(calibrate, "evaluate_step", real)
    bench = run_bench(cfg, log=lambda s: None)
    cal = bench["calibration"]
    raw, rgbb = cal["arms"]["raw"], cal["arms"]["rgbb_noshift"]
    assert [e["step"] for e in raw["curve"]] == [0, 1, 2] and [e["step"] for e in rgbb["curve"]] == [0, 1, 2]
    assert raw["curve"][:2] == first  # the evaluations before the interruption were kept, not redone
    assert raw["loss_history"] and raw["loss_history"][-1]["step"] == 2
    assert not (arm / "trainer").exists()  # the checkpoint goes once the arm is finished
    for e in raw["curve"] + rgbb["curve"]:
        assert e["nll_door"] > 0 and e["doors"] > 0 and e["door_gap"] is not None
        assert 0 <= e["wall_id_acc"] <= 1 and 0 <= e["wall_id_prior_acc"] <= 1
        assert "extent_corr" in e and e["extent_mae_m"] >= 0
        assert 0 <= e["door_count_acc"] <= 1 and 0 <= e["window_count_prior_acc"] <= 1
        assert e["along_wall_err_m"] >= 0 and e["along_wall_mean_err_m"] >= 0 and e["door_attention_ratio"] > 0
    # a fresh wrap's code columns start non-zero (RGBBConfig.code_init="linear"): the RGBB arm reads its code from
    # the first step, so the two arms differ already at step 0 (same host weights, same data)
    assert rgbb["curve"][0]["nll_door"] != pytest.approx(raw["curve"][0]["nll_door"], abs=1e-7)

    data = json.loads((tmp_path / "bench" / "results.json").read_text())
    assert set(data["calibration"]["arms"]) == {"raw", "rgbb_noshift"}
    md = (tmp_path / "bench" / "results.md").read_text()
    assert "## Calibration" in md and "wall-id acc" in md and "calibration.png" in md
    assert "Calibration only (no variant tasks)" in md and "2 steps x batch 2" in md  # the header says how it trained
    assert (tmp_path / "bench" / "plots" / "calibration.png").is_file()
    assert data["gate"] is None  # no pretraining and no variants: nothing for the gate to check

    stamp = (arm / "calibration.json").stat().st_mtime_ns
    run_bench(cfg, log=lambda s: None)  # finished arms are reused
    assert (arm / "calibration.json").stat().st_mtime_ns == stamp


def test_calibration_refuses_a_task_without_doors(tmp_path):
    from spatiallm_rgbb.bench.calibrate import run_calibration

    with pytest.raises(ValueError, match="--target arch"):
        run_calibration(_cfg(tmp_path, target="walls"))
    with pytest.raises(ValueError, match="calibration_every"):
        _cfg(tmp_path, calibration_every=0)


def test_count_accuracy_compares_decoded_and_true_opening_counts(tmp_path):
    from spatiallm_rgbb.bench.calibrate import count_accuracy

    rec = lambda i, text: SceneRecord(f"s{i}", np.zeros((1, 3)), np.zeros((1, 3)), Layout.from_text(text),
                                      np.zeros(1, int))
    one_door = ANSWER.split("\ndoor_1")[0]
    recs = [rec(0, ANSWER), rec(1, one_door), rec(2, one_door)]
    (tmp_path / "s0.txt").write_text(one_door + "\n")  # 1 door decoded, 2 true: wrong
    (tmp_path / "s1.txt").write_text(one_door + "\n")  # right
    # s2: no prediction file -> an empty layout, 0 doors: wrong
    got = count_accuracy(tmp_path, recs, {"door_count": 1, "window_count": 0})
    assert got["door_count_acc"] == pytest.approx(1 / 3) and got["door_count_prior_acc"] == pytest.approx(2 / 3)
    assert got["window_count_acc"] == pytest.approx(1.0) and got["window_count_prior_acc"] == pytest.approx(1.0)
