"""Smoke run of benchmarks/end_to_end.py (issue 21) at the tiniest size: the report's keys and their content.

One in-process run of every section (forced-length generate wrapped / unwrapped, the infer command on a folder,
the Trainer step in the three recipes with the cheaper-path rows), shared by the tests below. No wall-clock
limits are asserted: only what the numbers must be by construction.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TOKENS = (4, 8)


def _load_bench():
    name = "rgbb_end_to_end_bench"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "end_to_end.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


bench = _load_bench()


def _argv(out: Path, *extra: str) -> list:
    return ["--size", "tiny", "--tokens", ",".join(map(str, TOKENS)), "--points", "800", "--train-points", "800",
            "--full-points", "600", "--repeats", "1", "--train-repeats", "1", "--cli-scenes", "2",
            "--encoders", "sonata", "--in-process", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e") / "end_to_end.json"
    torch.manual_seed(0)
    assert bench.main(_argv(out)) == 0
    return out, json.loads(out.read_text())


def test_report_has_the_issue_keys(run):
    _, report = run
    for key in ("infer", "infer_peak_ratio", "train", "device", "widths", "repeats", "machine"):
        assert key in report, key
    assert report["device"] == "cpu"
    assert report["widths"]["host"] == "tiny" and report["widths"]["llm"]["hidden_size"] == 64
    assert report["repeats"]["infer"] == 1 and report["repeats"]["train"] == 1
    assert report["machine"]["torch_threads"] == 1 and report["machine"]["load_average_at_start"]
    assert report["runs"][0]["load_average_at_end"] and report["runs"][0]["command"].startswith("python benchmarks/end_to_end.py")
    assert report["defaults"]["rgbb_config"]["prototype_grad"] == "never"  # the defaults, recorded


def test_inference_rows_per_forced_length(run):
    _, report = run
    assert sorted(report["infer"], key=int) == [str(t) for t in TOKENS]
    f = report["infer_by_encoder"]["sonata"]["foreground_fraction"]
    assert 0.3 < f < 0.9
    for t, row in report["infer"].items():
        for key in ("ratio", "floor", "iqr", "wall_s"):
            assert row[key] is not None, (t, key)
        assert row["ratio"] > 0 and row["wall_s"] > 0
        assert 1.0 < row["floor"] <= 1.0 + f  # 1 + f * e with 0 < e <= 1
        assert row["floor"] == pytest.approx(1.0 + f * row["encoder_share"], abs=2e-4)
        assert row["iqr"][0] <= row["ratio"] <= row["iqr"][1]
        assert row["same_decode"]["ratio"] > 0 and row["same_decode"]["n"] == row["n"]
    assert report["infer_peak_ratio"] > 0
    # the plugin runs once per scene: one outermost encoder call per generate, wrapped or not
    enc = report["infer_by_encoder"]["sonata"]
    assert enc["encoder_calls_wrapped"] == [1] and enc["encoder_calls_unwrapped"] == [1]


def test_both_variants_decode_the_forced_count(run):
    out, _ = run
    lines = bench.read_lines(out.with_suffix(".partial.jsonl"))
    infer = [x for x in lines if x.get("id") == f"infer/sonata/{TOKENS[-1]}" and not x.get("progress")]
    assert infer, "the longest forced length's unit is in the partial file"
    for rep in infer[0]["result"]["repeats"]:
        assert {v: s["new_tokens"] for v, s in rep.items()} == {"unwrapped": TOKENS[-1], "auto": TOKENS[-1]}
        for s in rep.values():  # the shorter count is read off the same call, earlier
            assert s["tokens"][str(TOKENS[0])]["time_s"] <= s["tokens"][str(TOKENS[-1])]["time_s"]
            assert s["prefill_s"] <= s["tokens"][str(TOKENS[0])]["time_s"]


def test_training_rows_per_recipe(run):
    _, report = run
    assert list(report["train"]) == ["full", "freeze_point_tower", "train_proj_only"]
    rows = report["train"]
    for recipe, row in rows.items():
        for key in ("step_ratio", "step_floor", "peak_ratio", "trainable"):
            assert row[key] is not None, (recipe, key)
        assert row["step_ratio"] > 0 and row["peak_ratio"] > 0 and row["step_floor"] >= 1.0
        # the defaults train every plugin parameter but, beside a frozen encoder, the 3 x 16 code columns
        fixed = 0 if recipe == "full" else 3 * 16
        assert row["trainable"]["plugin_trainable"] == row["trainable"]["plugin_total"] - fixed, recipe
    # what the host trains per recipe: everything > LLM + projector > the projector only
    assert rows["full"]["host_trainable"] > rows["freeze_point_tower"]["host_trainable"] > rows["train_proj_only"]["host_trainable"] > 0
    # a frozen encoder adds nothing to the unwrapped step's encoder share but its forward; trained, its backward too
    assert rows["full"]["encoder_share"] > 0 and rows["freeze_point_tower"]["encoder_share"] > 0
    # the other exact paths: the code columns trained through the frozen encoder, filtered passes no-grad
    stem = report["train_by_encoder"]["sonata"]["freeze_point_tower"]
    trained = stem["variants"]["codetrained"]
    assert trained["trainable"]["plugin_trainable"] == trained["trainable"]["plugin_total"]
    assert trained["encoder_backward_s"] > 0.0  # the code's gradient back-propagates through the frozen encoder
    assert stem["encoder_backward_s"] == 0.0  # the defaults: nothing does
    assert rows["full"]["variants"]["protograd"]["trainable"]["plugin_trainable"] == rows["full"]["trainable"]["plugin_trainable"]
    assert rows["freeze_point_tower"]["optimizer_groups"]


def test_infer_command_per_scene_with_the_load_apart(run):
    _, report = run
    cli = report["infer_command"]["sonata"]
    assert cli["n"] == 2 and cli["ratio"] > 0  # 2 scenes x 1 repeat, paired per scene
    assert cli["per_scene_wall_s"] > 0 and cli["model_load_wall_s"] > 0
    assert [s["scene"] for s in cli["scenes"]["scenes"]] == ["scene_006", "scene_007"]


def test_goals_and_tables(run):
    out, report = run
    goals = report["goals"]
    assert goals and all(isinstance(g["met"], bool) for g in goals)
    assert any(g["goal"].startswith("train sonata freeze_point_tower [codetrained]") for g in goals)
    text = out.with_suffix(".txt").read_text()
    assert "| one scene, 0k points, prefill + 4 new tokens, sonata |" in text
    assert "Trainer step, `train_proj_only`" in text


def test_resume_and_assemble_rebuild_the_report(run, tmp_path):
    out, report = run
    partial = out.with_suffix(".partial.jsonl")
    n_lines = len(partial.read_text().splitlines())
    assert bench.main(_argv(out, "--resume")) == 0  # every unit finished: nothing runs again
    assert len(partial.read_text().splitlines()) == n_lines
    other = tmp_path / "again.json"
    assert bench.main(_argv(other, "--assemble", "--partial", str(partial))) == 0
    again = json.loads(other.read_text())
    assert again["infer"] == report["infer"] and again["train"] == report["train"]


def test_a_stopped_unit_keeps_its_repeats_marked_partial():
    line = {"id": "infer/sonata/4", "unit": {"kind": "infer", "encoder": "sonata", "tokens": 4, "points": 800},
            "progress": True,
            "result": {"summary": {"tokens": {"4": {"ratio": 1.2, "floor": 1.3, "iqr": [1.1, 1.3], "wall_s": 2.0,
                                                     "wrapped_wall_s": 2.4, "ratio_to_floor": 0.92,
                                                     "encoder_share": 0.4, "wall_ratio": 1.2, "n": 1}},
                                   "peak_ratio": 1.0, "rss_peak_ratio": 1.0, "prefill_ratio": 1.5,
                                   "unwrapped_peak_bytes": 10, "encoder_calls_wrapped": [1],
                                   "encoder_calls_unwrapped": [1]}, "repeats": []}}
    body = bench.assemble([line])
    assert body["infer"]["4"]["partial"] is True and body["infer"]["4"]["ratio"] == 1.2


def test_cuda_device_without_cuda_says_so(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        bench.main(_argv(tmp_path / "x.json", "--device", "cuda", "--sections", "infer", "--tokens", "2"))


def test_assemble_merges_the_partial_files_of_several_runs(run, tmp_path):
    out, report = run
    lines = bench.read_lines(out.with_suffix(".partial.jsonl"))
    infer = tmp_path / "infer.partial.jsonl"
    train = tmp_path / "train.partial.jsonl"
    runs = [x for x in lines if "run" in x or "run_end" in x]
    assert runs and runs[0]["run"]["machine"]["cpu_model"]
    infer.write_text("".join(json.dumps(x) + "\n" for x in runs + [x for x in lines if x.get("id", "").startswith(("infer", "cli"))]))
    train.write_text("".join(json.dumps(x) + "\n" for x in [x for x in lines if x.get("id", "").startswith("train")]))
    merged = tmp_path / "merged.json"
    assert bench.main(_argv(merged, "--assemble", "--partial", f"{infer},{train}")) == 0
    again = json.loads(merged.read_text())
    assert again["infer"] == report["infer"] and again["train"] == report["train"]
    assert again["runs"][0]["command"] == report["runs"][0]["command"]
    assert again["machine"]["load_average_1min_range"][0] <= again["machine"]["load_average_1min_range"][1]


def test_extrapolated_ratio_keeps_the_prefill_and_scales_the_decode():
    def run(prefill, per_token, encoder, t=600):
        total = prefill + per_token * (t - 1)
        return {"tokens": {str(t): {"time_s": total, "wall_s": 2 * total}}, "prefill_s": prefill, "encoder_s": encoder}

    repeats = [{"unwrapped": run(30.0, 0.1, 18.0), "auto": run(40.0, 0.1, 27.0)}]
    row = bench.extrapolate(repeats, 600, 1500, f=0.5)
    assert row["ratio"] == pytest.approx((40 + 0.1 * 1499) / (30 + 0.1 * 1499), abs=1e-4)
    assert row["floor"] == pytest.approx(1 + 0.5 * 18 / (30 + 0.1 * 1499), abs=1e-4)
    assert row["wall_s"] == pytest.approx(2 * (30 + 0.1 * 1499), abs=0.1)
    assert "not measured" in row["method"]


def test_same_decode_ratio_pools_the_decode_of_both_runs():
    """Known answer: decode times 100 s (unwrapped) and 80 s (wrapped, the machine's noise), prefills 30 / 40 s:
    the measured ratio (40 + 80) / (30 + 100) < 1, the pooled one (40 + 90) / (30 + 90)."""
    def run(prefill, decode, t=600):
        return {"tokens": {str(t): {"time_s": prefill + decode}}, "prefill_s": prefill}

    repeats = [{"unwrapped": run(30.0, 100.0), "auto": run(40.0, 80.0)},
               {"unwrapped": run(30.0, 90.0), "auto": run(40.0, 90.0)}]
    row = bench.same_decode(repeats, 600)
    assert row["n"] == 2
    assert sorted(row["iqr"]) == row["iqr"]
    assert row["ratio"] == pytest.approx(((40 + 90) / (30 + 90) + (40 + 90) / (30 + 90)) / 2, abs=1e-9)
    assert row["decode_s_per_token"]["unwrapped"] == pytest.approx((100 / 599 + 90 / 599) / 2)
    assert row["decode_s_per_token"]["wrapped"] == pytest.approx((80 / 599 + 90 / 599) / 2)
