"""Smoke run of benchmarks/overhead.py at the tiniest size: structure of the report and paired ratios."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _load_bench():
    name = "rgbb_overhead_bench"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "overhead.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses need the module registered while it executes
    spec.loader.exec_module(module)
    return module


bench = _load_bench()


def test_paired_ratios_are_per_repeat_not_ratios_of_medians():
    u = [1.0, 2.0, 10.0]
    w = [3.0, 2.0, 11.0]
    repeats = [{"unwrapped": {"wall_s": a}, "auto": {"wall_s": b}} for a, b in zip(u, w)]
    assert bench.paired_ratios(repeats, "auto", "wall_s") == [3.0, 1.0, 1.1]
    s = bench.spread(bench.paired_ratios(repeats, "auto", "wall_s"))
    assert s == pytest.approx({"median": 1.1, "q1": 1.05, "q3": 2.05, "min": 1.0, "max": 3.0, "n": 3})
    assert np.median(w) / np.median(u) == 1.5  # what an unpaired summary would have reported
    # a missing measurement gives no ratio instead of a wrong one
    assert bench.paired_ratios([{"unwrapped": {"peak_bytes": None}, "auto": {"peak_bytes": 5}}], "auto", "peak_bytes") == [None]
    assert bench.spread([None])["n"] == 0


def test_variant_names_and_configs():
    assert bench.approx_variant(512) == "approx@512"
    assert bench.variant_config("approx@512").prototype_point_budget == 512
    assert bench.variant_config("separate").prototype_passes == "separate"
    assert bench.variant_config("auto").prototype_passes == "auto"
    for bad in ("approx", "approx@0", "approx@x", "fast"):
        with pytest.raises(ValueError, match="variant must be one of"):
            bench.check_variant(bad)


def test_variant_switcher_alternates_one_model_with_identical_plugin_weights(host):
    import spatiallm_rgbb as rgbb

    before = {k: v.clone() for k, v in host.state_dict().items()}
    switcher = bench.VariantSwitcher(host)
    switcher.set("auto")
    first = {k: v.clone() for k, v in rgbb.get_plugin(host).state_dict().items()}
    for variant in ("separate", "codefrozen", "codetrained", "approx@64", "auto"):
        switcher.set(variant)
        plugin = rgbb.get_plugin(host)
        assert plugin.config.to_dict() == bench.variant_config(variant).to_dict()
        for k, v in plugin.state_dict().items():
            assert torch.equal(v, first[k]), (variant, k)
        assert plugin.code_stem.weight.requires_grad == (variant != "codefrozen")
    switcher.set("unwrapped")
    assert not rgbb.is_wrapped(host)
    after = host.state_dict()
    assert after.keys() == before.keys() and all(torch.equal(after[k], before[k]) for k in before)


def test_make_input_reports_the_foreground_fraction_of_its_rows(tokenizer):
    inp = bench.make_input(1500, tokenizer)
    assert inp.rows.shape == (1500, 12)
    codes = inp.rows[:, 9:].numpy()
    assert inp.foreground_fraction == pytest.approx(float((codes > 0).any(axis=1).mean()))
    assert sum(inp.group_counts.values()) == 1500
    assert inp.group_counts["other"] == int((codes == 0).all(axis=1).sum())
    assert inp.describe()["floor_1_plus_f"] == pytest.approx(1 + inp.foreground_fraction, abs=1e-4)
    assert inp.answer_ids.numel() > 10 and inp.prompt_ids.numel() > 10
    with pytest.raises(ValueError, match="n_points must be >= 64"):
        bench.make_input(10, tokenizer)


def test_prototype_agreement_is_one_for_identical_prototypes_and_drops_with_a_perturbation():
    g = torch.Generator().manual_seed(0)
    exact = torch.randn(3, 16, generator=g)
    present = torch.tensor([True, False, True])
    same = bench.prototype_agreement([(exact, present)], [(exact.clone(), present)])
    assert same["cosine_per_group"] == pytest.approx([1.0, 1.0], abs=1e-6) and same["max_abs_diff"] == 0.0
    other = exact.clone()
    other[2, 5] += 0.5  # group 2 moves, group 0 does not; group 1 is absent and must not count
    other[1] += 100.0
    moved = bench.prototype_agreement([(exact, present)], [(other, present)])
    assert len(moved["cosine_per_group"]) == 2
    assert moved["cosine_per_group"][0] == pytest.approx(1.0, abs=1e-6)
    assert moved["cosine_per_group"][1] < 1.0 - 1e-4 and moved["cosine_min"] == moved["cosine_per_group"][1]
    assert moved["max_abs_diff"] == pytest.approx(0.5)
    assert bench.prototype_agreement([(exact, torch.zeros(3, dtype=torch.bool))], [(other, present)])["cosine_min"] is None


def test_cross_group_cosine_is_the_largest_between_two_present_groups():
    e = torch.eye(3, 4)
    protos = torch.stack([e[0], e[0] + 0.1 * e[1], e[2]])  # groups 0 and 1 nearly parallel, 2 orthogonal to both
    both = bench.cross_group_cosine([(protos, torch.tensor([True, True, True]))])
    assert both == pytest.approx(float(torch.nn.functional.cosine_similarity(protos[0], protos[1], dim=0)))
    assert bench.cross_group_cosine([(protos, torch.tensor([True, False, True]))]) == pytest.approx(0.0, abs=1e-7)
    assert bench.cross_group_cosine([(protos, torch.tensor([True, False, False]))]) is None


def _target_case(encoder_ratio, approx_ratio, approx_cosine, train_ratio):
    one = lambda v: bench.spread([v])  # noqa: E731
    prefill = {"op": "prefill", "n_points": 1000, "floor": 1.5, "foreground_fraction": 0.5, "repeats": [],
               "variants": ["unwrapped", "auto", "approx@64"],
               "ratios": {"auto": {"encoder_cpu_s": one(encoder_ratio)}, "approx@64": {"encoder_cpu_s": one(approx_ratio)}},
               "prototypes": {"approx@64": {"cosine_min": approx_cosine}}}
    train = {"op": "train_frozen", "n_points": 1000, "floor": 1.5, "foreground_fraction": 0.5, "repeats": [],
             "variants": ["unwrapped", "auto"], "ratios": {"auto": {"cpu_s": one(train_ratio)}}, "prototypes": {}}
    return {"host": "tiny", "encoder": "sonata", "rows": [prefill, train]}


@pytest.mark.parametrize(
    "encoder_ratio,approx_ratio,approx_cosine,train_ratio,met",
    [
        (1.60, 1.20, 0.995, 1.10, {"encoder": True, "approx": True, "train": True}),
        (1.70, 1.20, 0.95, 1.20, {"encoder": False, "approx": False, "train": False}),  # 1.70 > 1.1 x floor 1.5
        (1.65, 1.30, 0.999, 1.15, {"encoder": True, "approx": False, "train": True}),  # at the limits: met
    ],
)
def test_targets_are_met_exactly_when_the_measurement_is_within_its_limit(
    encoder_ratio, approx_ratio, approx_cosine, train_ratio, met
):
    targets = {t["target"].split("_")[0]: t for t in bench.evaluate_targets(
        [_target_case(encoder_ratio, approx_ratio, approx_cosine, train_ratio)], "cpu")}
    assert set(targets) == {"encoder", "approx", "train"}
    assert {k: t["met"] for k, t in targets.items()} == met
    assert targets["encoder"]["limit"] == pytest.approx(1.65) and targets["encoder"]["value"] == encoder_ratio
    assert targets["approx"]["cosine_min"] == approx_cosine


def test_plans_and_bad_arguments():
    assert bench.parse_plan("prefill=10000,5e4; train_full=100") == {"prefill": [10_000, 50_000], "train_full": [100]}
    assert bench.parse_plan("") == {}
    for bad in ("decode=10", "prefill", "prefill=10"):
        with pytest.raises(ValueError, match="plan entry"):
            bench.parse_plan(bad)
    _, quick = bench.parse_args(["--quick"])
    assert quick.case_plan("tiny", "utonia") == {"prefill": [10_000, 50_000], "train_frozen": [10_000],
                                                 "train_full": [10_000]}
    assert quick.case_plan("spatiallm1.1", "sonata") == {"prefill": [10_000]}
    assert quick.case_plan("spatiallm1.1", "utonia") == {}  # skipped
    assert quick.threads == 1 and quick.repeats == {"tiny": 2, "spatiallm1.1": 1}
    _, full = bench.parse_args(["--plan", "tiny/utonia:prefill=2000", "--big-separate"])
    assert full.case_plan("tiny", "utonia") == {"prefill": [2000]}
    assert full.case_plan("tiny", "sonata")["train_frozen"] == [10_000, 50_000]
    kwargs = bench.case_kwargs(full, "spatiallm1.1", "sonata")
    assert kwargs["variants"]["prefill"] == ["unwrapped", "auto", "separate", "approx@8192"]
    assert kwargs["variants"]["train_full"] == ["unwrapped", "auto"]
    assert bench.case_kwargs(full, "tiny", "sonata")["variants"]["train_full"] == ["unwrapped", "auto", "nograd"]
    json.dumps(kwargs)  # shipped to the worker process as JSON
    for argv in (["--hosts", "huge"], ["--plan", "tiny:decode=10"], ["--plan", "big:prefill=100"], ["--repeats", "0"]):
        with pytest.raises(SystemExit):
            bench.parse_args(argv)


def test_smoke_run_structure_and_paired_ratios(tmp_path):
    plan = {"prefill": [1500], "train_frozen": [1500]}
    case = bench.run_case("tiny", "sonata", plan=plan, repeats=2, warmup=0, budgets=[128], case_warmup=False,
                          threads=1, log=lambda m: None)
    json.dumps(case)  # the worker ships it as JSON
    assert case["host"] == "tiny" and case["encoder"] == "sonata" and case["threads"] == 1
    assert [r["op"] for r in case["rows"]] == ["prefill", "train_frozen"]
    prefill, train = case["rows"]
    assert prefill["variants"] == ["unwrapped", "auto", "separate", "approx@128"]
    assert case["plan"] == plan and case["inputs"][0]["n_points"] == 1500
    assert train["variants"] == ["unwrapped", "auto"]
    assert prefill["floor"] == pytest.approx(1 + prefill["foreground_fraction"])
    for row in case["rows"]:
        assert len(row["repeats"]) == 2
        for rep in row["repeats"]:
            assert set(rep) == set(row["variants"])
            for variant, sample in rep.items():
                assert sample["wall_s"] > 0 and sample["cpu_s"] >= 0
                assert sample["encoder_calls"] == 1  # the outermost backbone call only, filtered passes nested
                assert 0 < sample["encoder_wall_s"] <= sample["wall_s"]
                assert sample["state_bytes"] > 0
                if sample["peak_bytes"] is not None:
                    assert sample["peak_bytes"] >= sample["state_bytes"]
            assert rep["unwrapped"]["filtered_calls"] == 0
            assert rep["auto"]["filtered_calls"] == 1  # batched: one call for the three groups
        for variant in row["variants"][1:]:
            for key in bench.RATIO_FIELDS:
                paired = [r[variant][key] / r["unwrapped"][key] for r in row["repeats"]
                          if r[variant][key] is not None and r["unwrapped"][key]]
                summary = row["ratios"][variant][key]
                if paired:
                    assert summary["median"] == pytest.approx(float(np.median(paired)))
                    assert summary["min"] == pytest.approx(min(paired)) and summary["max"] == pytest.approx(max(paired))
                    assert summary["n"] == len(paired)
                else:
                    assert summary["median"] is None
    groups_present = sum(1 for k in ("furniture", "wall", "opening") if case["inputs"][0]["group_counts"][k] > 0)
    assert all(r["separate"]["filtered_calls"] == groups_present for r in prefill["repeats"])
    # the wrapped model computed the same prototypes batched and separately; the approximation is reported
    assert prefill["prototypes"]["separate"]["max_abs_diff"] < 1e-4
    assert prefill["prototypes"]["separate"]["cosine_min"] > 0.9999
    assert len(prefill["prototypes"]["separate"]["cosine_per_group"]) == 2 * groups_present
    # 128 of the ~370 points per group: the approximate prototypes differ from the exact ones, measurably
    approx = prefill["prototypes"]["approx@128"]
    assert approx["cosine_min"] == min(approx["cosine_per_group"]) and len(approx["cosine_per_group"]) == 2 * groups_present
    assert approx["cosine_min"] < 1.0 - 1e-6 and approx["max_abs_diff"] > 1e-4
    assert prefill["exact_cross_group_cosine_max"] < 0.9999  # different groups differ

    targets = bench.evaluate_targets([case], "cpu")
    names = {t["target"] for t in targets}
    assert {"encoder_exact_within_10pct_of_floor", "approx_encoder_le_1.25_cos_ge_0.99", "train_frozen_le_1.15"} <= names
    for t in targets:  # "met" is the measured median against the limit (and the cosine, for the approximation)
        expected = t["value"] <= t["limit"]
        if t["target"].startswith("approx_"):
            expected = expected and t["cosine_min"] >= 0.99
        assert t["met"] is expected, t
    enc = next(t for t in targets if t["target"] == "encoder_exact_within_10pct_of_floor")
    assert enc["value"] == prefill["ratios"]["auto"]["encoder_cpu_s"]["median"]
    assert enc["met"] == (enc["value"] <= 1.10 * prefill["floor"])

    png = tmp_path / "overhead.png"
    bench.plot([case], png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = {"machine": bench.machine_info(1, "cpu"), "results": [case],
              "targets": {"cpu": targets, "wall": bench.evaluate_targets([case], "wall")}}
    lines = bench.summary_lines(report)
    assert any("approx@128" in line and "prefill" in line for line in lines)
    assert any(line.startswith("targets (cpu basis)") for line in lines)


def test_malloc_counter_sees_torch_cpu_allocations(tmp_path):
    """The preloaded interposer counts torch's CPU allocations: a 64 MiB tensor raises the peak by >= 64 MiB and
    its release brings the live count back, which the resident set cannot show reliably."""
    import subprocess

    shim = bench.build_malloc_shim(tmp_path)
    if shim is None:
        pytest.skip("needs Linux, glibc and a C compiler")
    script = (
        "import json, sys, torch; sys.path.insert(0, %r); import overhead as b; m = b.MallocCounter(); "
        "assert m.available; base = m.reset(); t = torch.ones(64 << 20, dtype=torch.uint8); del t; "
        "print(json.dumps({'peak': m.peak() - base, 'live': m.live() - base}))" % str(ROOT / "benchmarks")
    )
    env = {**__import__("os").environ, "LD_PRELOAD": str(shim), bench.MALLOC_SHIM_ENV: str(shim)}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["peak"] >= 64 << 20 and abs(got["live"]) < 1 << 20
    # without the preload the counter says it is unavailable instead of reporting zeros
    assert not bench.MallocCounter().available
