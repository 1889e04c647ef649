"""The synthetic ablation benchmark: variants, naive fusion, controls, decoding, report, and a --quick smoke run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import spatiallm_rgbb
from spatiallm_rgbb.bench import BenchConfig, get_variants
from spatiallm_rgbb.bench.naive_fusion import FUSION_ATTR, attach_naive_fusion, pooled_grid_coords
from spatiallm_rgbb.bench.decode import decode_to_layout
from spatiallm_rgbb.bench.prepare import random_code_control
from spatiallm_rgbb.bench.report import aggregate, compare
from spatiallm_rgbb.models.reference import build_reference_host


# ---------------------------------------------------------------------------------------------- variants
def test_variants_differ_only_in_what_they_ablate():
    base = spatiallm_rgbb.RGBBConfig().to_dict()
    full = get_variants(["full"])[0].rgbb_config().to_dict()
    assert full == base  # the full variant gets the package defaults, no tuning of its own
    for name, field in (("no_ratio", "lambda_ratio"), ("no_budget", "lambda_budget"), ("no_entropy", "lambda_entropy")):
        cfg = get_variants([name])[0].rgbb_config().to_dict()
        assert cfg[field] == 0.0 and base[field] > 0
        assert {k for k in cfg if cfg[k] != base[k]} == {field}
    noshift = get_variants(["rgbb_noshift"])[0].rgbb_config()
    assert noshift.use_shift is False
    random = get_variants(["random_code"])[0]
    assert random.rgbb_config().to_dict() == base and random.code == "random"
    raw = get_variants(["raw"])[0]
    assert raw.rgbb_config() is None and not raw.uses_code
    with pytest.raises(ValueError, match="unknown benchmark variants"):
        get_variants(["raw", "nope"])


def test_random_code_control_keeps_counts_and_is_fixed_per_scene():
    groups = np.repeat(np.arange(4), [50, 30, 15, 5])
    ctrl = random_code_control("test")
    a, b, c = ctrl(groups, 3), ctrl(groups, 3), ctrl(groups, 4)
    assert np.array_equal(np.bincount(a, minlength=4), [50, 30, 15, 5])
    assert np.array_equal(a, b)  # the same scene gets the same random code every time (train epochs, seeds)
    assert not np.array_equal(a, c) and not np.array_equal(a, groups)


# ---------------------------------------------------------------------------------------------- naive fusion
def _host_and_rows(seed: int = 0, n: int = 300):
    model, tok = build_reference_host("tiny", seed=seed, point_overrides={"num_bins": 320})
    g = torch.Generator().manual_seed(seed)
    grid = torch.randint(0, 60, (n, 3), generator=g)
    xyz = grid.float() * 0.1
    rgb = torch.rand(n, 3, generator=g) * 2 - 1
    groups = torch.randint(0, 4, (n,), generator=g)
    code = torch.zeros(n, 3)
    code[groups > 0, groups[groups > 0] - 1] = 1.0
    rows = torch.cat([grid.float(), xyz, rgb, code], dim=1)
    ids = tok("<|point_start|><|point_pad|><|point_end|>wall", add_special_tokens=False, return_tensors="pt")["input_ids"]
    return model, ids, rows


def test_naive_fusion_starts_as_raw_uses_the_code_and_removes_cleanly():
    model, ids, rows = _host_and_rows()
    keys = set(model.state_dict())
    with torch.no_grad():
        raw = model(input_ids=ids, point_clouds=rows[None, :, :9]).logits
    fusion = attach_naive_fusion(model, seed=1)
    assert getattr(model, FUSION_ATTR) is fusion
    with torch.no_grad():
        fused = model(input_ids=ids, point_clouds=rows[None]).logits
    assert torch.equal(raw, fused)  # zero-initialised output projection: training starts from the raw model
    with torch.no_grad():
        fusion.out.weight.normal_(0, 0.5)
        a = model(input_ids=ids, point_clouds=rows[None]).logits
        flipped = rows.clone()
        flipped[:, 9:] = flipped[:, 9:].roll(1, dims=1)
        b = model(input_ids=ids, point_clouds=flipped[None]).logits
    assert not torch.allclose(a, b)  # the semantic tokens carry the code
    with pytest.raises(ValueError, match="expected 6 .* or 9"):
        model(input_ids=ids, point_clouds=rows[None, :, :11])
    fusion.remove()
    assert not hasattr(model, FUSION_ATTR) and set(model.state_dict()) == keys
    assert not model.point_backbone._forward_hooks and not model.point_backbone._forward_pre_hooks
    with torch.no_grad():
        assert torch.equal(model(input_ids=ids, point_clouds=rows[None, :, :9]).logits, raw)


def test_naive_fusion_tokens_line_up_with_the_host_tokens():
    model, _, rows = _host_and_rows(n=500)
    fusion = attach_naive_fusion(model, seed=0)
    data = {"coord": rows[:, 3:6], "grid_coord": rows[:, :3].int(), "batch": torch.zeros(len(rows), dtype=torch.long)}
    host_grid = pooled_grid_coords(model.point_backbone, {**data, "feat": rows[:, 3:9]})
    sem_grid = pooled_grid_coords(fusion.encoder, {**data, "feat": rows[:, 9:12]})
    assert host_grid.shape[0] < len(rows)  # pooling happened
    assert torch.equal(host_grid, sem_grid)
    assert fusion.encoder.enc_channels[-1] == model.point_backbone.enc_channels[-1] // 2


# ---------------------------------------------------------------------------------------------- decoding
def test_decode_to_layout_undoes_bins_and_shift():
    text = "wall_0=Wall(10,20,0,40,20,0,25,2)\nbbox_0=Bbox(chair,5,5,3,160,8,8,16)\nnot a line"
    layout, parsed, total = decode_to_layout(text, np.array([1.0, 2.0, 0.5]), 320, "s")
    w = layout.walls[0]
    assert (parsed, total) == (2, 3)
    assert math.isclose(w.ax, 10 * 0.1 + 1.0) and math.isclose(w.ay, 20 * 0.1 + 2.0) and math.isclose(w.az, 0.5)
    assert math.isclose(w.bx, 5.0) and math.isclose(w.height, 25 / 320 * 25.6)
    b = layout.bboxes[0]
    assert math.isclose(b.position_z, 3 * 0.1 + 0.5) and math.isclose(b.scale_z, 16 / 320 * 20.0)
    assert math.isclose(b.angle_z, 160 / 320 * 2 * 6.2832 - 6.2832, abs_tol=1e-9)


def test_token_line_kinds_follow_the_lines():
    from spatiallm_rgbb.bench.evaluate import token_line_kinds
    from spatiallm_rgbb.models.tokenizer import build_layout_tokenizer

    tok = build_layout_tokenizer()
    text = "wall_0=Wall(1,2,0,3,4,0,5,6)\ndoor_0=Door(wall_0,1,2,3,4,5)\nbbox_0=Bbox(sofa,1,2,3,4,5,6,7)"
    ids, kinds = token_line_kinds(tok, text)
    assert ids == tok(text, add_special_tokens=False)["input_ids"] and len(kinds) == len(ids)
    decoded = {k: tok.decode([i for i, kk in zip(ids, kinds) if kk == k]) for k in ("wall", "door", "box")}
    assert decoded["wall"].strip() == "wall_0=Wall(1,2,0,3,4,0,5,6)"
    assert decoded["door"].strip() == "door_0=Door(wall_0,1,2,3,4,5)"
    assert decoded["box"] == "bbox_0=Bbox(sofa,1,2,3,4,5,6,7)"
    assert set(kinds) == {"wall", "door", "box"}


# ---------------------------------------------------------------------------------------------- report
def _task(variant, seed, f1, cond="base"):
    metrics = {"layout_f1@0.25": f1, "box_f1@0.25": None}
    return {"status": "ok", "variant": variant, "seed": seed, "parameters": {"trainable": 10, "plugin": 1},
            "train": {"train_time_s": 2.0, "final_loss": 1.0},
            "conditions": {cond: {"metrics": metrics, "control": None,
                                  "generation": {"latency_s": 0.5, "prefill_s": 0.1, "new_tokens_mean": 9,
                                                 "truncated": 0}}}}


def test_aggregate_and_seed_spread_verdicts():
    tasks = [_task("full", s, v) for s, v in enumerate([0.50, 0.52, 0.54])]
    tasks += [_task("raw", s, v) for s, v in enumerate([0.30, 0.31, 0.35])]
    tasks += [_task("rgbb_noshift", s, v) for s, v in enumerate([0.49, 0.55, 0.50])]
    tasks += [_task("no_ratio", 0, 0.51)]
    rows = aggregate({"tasks": tasks, "config": {}})
    full = rows["full"]["metrics"]["layout_f1@0.25"]
    assert full["n"] == 3 and math.isclose(full["mean"], 0.52) and math.isclose(full["std"], 0.02)
    assert rows["full"]["metrics"]["box_f1@0.25"]["mean"] is None
    c = compare(rows, "full", "raw", "layout_f1@0.25")
    assert math.isclose(c["diff"], 0.20) and c["verdict"] == "beyond seed spread"
    assert compare(rows, "full", "rgbb_noshift", "layout_f1@0.25")["verdict"] == "within seed spread"
    single = compare(rows, "full", "no_ratio", "layout_f1@0.25")
    assert single["spread_from_full"] is False and math.isclose(single["spread"], 0.02)
    assert compare(rows, "full", "missing", "layout_f1@0.25") is None


def test_code_sensitivity_measures_what_the_controls_change():
    from spatiallm_rgbb.bench.report import code_sensitivity

    def cond(nll, f1):
        return {"metrics": {"nll_opening": nll, "layout_f1@0.25": f1}, "control": None,
                "generation": {"latency_s": 0.5, "prefill_s": 0.1, "new_tokens_mean": 9, "truncated": 0}}

    task = _task("full", 0, 0.5)
    task["conditions"] = {"base": cond(0.70, 0.50), "perturb": cond(0.75, 0.40), "intensity_0.5": cond(0.71, 0.50)}
    sens = code_sensitivity(aggregate({"tasks": [task], "config": {}}))
    assert math.isclose(sens["max_abs_delta_nll"], 0.05) and math.isclose(sens["max_abs_delta_f1"], 0.10)
    assert code_sensitivity(aggregate({"tasks": [_task("raw", 0, 0.3)], "config": {}})) is None


def test_controls_on_one_seed_are_compared_with_that_seed_only():
    """Controls run on the first seed's model: a control identical to that model's plain evaluation must show no
    change, even though the plain row's mean is over three seeds (a mean-vs-mean comparison would mix seeds)."""
    from spatiallm_rgbb.bench.report import code_sensitivity

    tasks = [_task("full", s, v) for s, v in enumerate([0.40, 0.50, 0.60])]
    tasks[0]["conditions"]["perturb"] = dict(tasks[0]["conditions"]["base"])
    rows = aggregate({"tasks": tasks, "config": {}})
    assert rows["full"]["metrics"]["layout_f1@0.25"]["mean"] == pytest.approx(0.50)
    c = compare(rows, "full@perturb", "full", "layout_f1@0.25")
    assert c["diff"] == pytest.approx(0.0) and c["n_b"] == 1 and c["verdict"] == "within seed spread"
    assert code_sensitivity(rows)["max_abs_delta_f1"] == pytest.approx(0.0)
    tasks[0]["conditions"]["perturb"] = _task("full", 0, 0.30)["conditions"]["base"]
    rows = aggregate({"tasks": tasks, "config": {}})
    assert compare(rows, "full@perturb", "full", "layout_f1@0.25")["diff"] == pytest.approx(-0.10)
    assert code_sensitivity(rows)["max_abs_delta_f1"] == pytest.approx(0.10)


# ---------------------------------------------------------------------------------------------- smoke run
@pytest.mark.slow
def test_quick_bench_runs_end_to_end_and_resumes(tmp_path):
    from spatiallm_rgbb.bench.run import run_bench
    from spatiallm_rgbb.cli import build_parser

    argv = ["bench", "--quick", "--out", str(tmp_path / "x")]
    args = build_parser(argv).parse_args(argv)
    assert args._run.__module__ == "spatiallm_rgbb.bench.command" and args.quick

    cfg = BenchConfig.quick(str(tmp_path / "bench"), n_scenes=6, split=(0.67, 0.0, 0.33), max_test_scenes=2,
                            pretrain_steps=3, steps=2, batch_size=2, warmup_steps=0, max_new_tokens=8, seeds=(0, 1),
                            variants=("raw", "full", "naive_fusion"), intensities=(0.5,), probe=True, probe_steps=2,
                            probe_seeds=(0,), probe_train_scenes=2, probe_test_scenes=2)
    bench = run_bench(cfg, log=lambda s: None)
    assert [t["status"] for t in bench["tasks"]] == ["ok"] * 5  # raw x2, full x2, naive x1
    data = json.loads((tmp_path / "bench" / "results.json").read_text())
    rows = data["rows"]
    assert set(rows) == {"raw", "full", "full@perturb", "full@intensity_0.5", "naive_fusion", "floor_constant",
                         "floor_random"}
    assert rows["floor_random"]["seeds"] == [0, 1] and rows["floor_constant"]["trainable"] == 0
    gate = data["gate"]
    assert set(gate) >= {"wall_gap", "extent_corr", "wall_f1_corrected", "constant_wall_f1_corrected", "passed"}
    assert gate["passed"] is False  # 3 pretraining steps cannot read anything
    for target in ("door", "window", "furniture"):
        assert set(data["probe"][target]) == {"raw", "rgbb", "random_code", "rgbb_shift", "frozen_raw", "frozen_rgbb",
                                              "frozen_random_code"}
        assert data["probe"][target]["raw"]["seeds"] == [0] and data["probe"][target]["frozen_rgbb"]["seeds"] == [0]
    assert "corr_wall_f1@0.25" in rows["raw"]["metrics"] and "nll_door" in rows["raw"]["metrics"]
    assert rows["raw"]["seeds"] == [0, 1] and rows["naive_fusion"]["seeds"] == [0]
    assert rows["full@perturb"]["seeds"] == [0]  # controls on the first control_seeds (1) seeds only

    # the shared pretrained host: trained once, every variant starts from its weights
    weights = tmp_path / "bench" / "pretrained" / "sonata" / "model.safetensors"
    assert data["pretrained"]["sonata"]["train"]["steps"] == 3 and weights.is_file()
    from safetensors.torch import load_file

    from spatiallm_rgbb.bench.hosts import build_host, build_variant_model
    from spatiallm_rgbb.bench.prepare import load_tokenizer
    from spatiallm_rgbb.bench.variants import get_variants

    saved = load_file(str(weights))
    tok = load_tokenizer(tmp_path / "bench")
    full = build_variant_model(get_variants(["full"])[0], tok, cfg, 1)
    host_state = {k: v for k, v in full.state_dict().items() if not k.startswith("rgbb.")}
    assert set(host_state) == set(saved) and all(torch.equal(host_state[k], saved[k]) for k in saved)
    scratch = build_host("sonata", tok, cfg, 1).state_dict()
    assert any(not torch.equal(scratch[k], saved[k]) for k in saved)  # pretraining changed the weights
    reading = rows["raw"]["metrics"]["nll_all_other_scene"]["mean"]
    assert reading is not None and reading > 0
    assert "Do the models read their point tokens" in (tmp_path / "bench" / "results.md").read_text()
    assert rows["full"]["trainable"] > rows["raw"]["trainable"] and rows["raw"]["plugin_params"] == 0
    assert data["reference"]["gt_quantized"]["layout_f1@0.25"] == pytest.approx(1.0)
    assert rows["full"]["metrics"]["nll_all"]["mean"] > 0
    for key in ("layout_f1@0.25", "box_f1@0.5", "thin_recall@0.5", "lowsupport_box_f1@0.25", "nll_opening"):
        assert key in rows["full"]["metrics"]
    md = (tmp_path / "bench" / "results.md").read_text()
    assert "Honesty" in md and "Smoke run" in md and "Reading gate" in md and "Mechanism probe" in md
    assert "Floor: constant answer" in md and "Wall F1c@.25" in md
    plots = tmp_path / "bench" / "plots"
    assert (plots / "control_strength.png").is_file() and (plots / "layout_f1_at_0.25.png").is_file()
    full_result = tmp_path / "bench" / "runs" / "full" / "seed0" / "result.json"
    stamp, weights_stamp = full_result.stat().st_mtime_ns, weights.stat().st_mtime_ns
    again = run_bench(cfg, log=lambda s: None)  # finished tasks are reused, nothing retrained
    assert full_result.stat().st_mtime_ns == stamp and weights.stat().st_mtime_ns == weights_stamp
    assert again["tasks"][0]["train"] == bench["tasks"][0]["train"]


def test_run_workers_keeps_payload_order_in_and_out_of_process():
    from spatiallm_rgbb.bench.tasks import run_workers

    payloads = [-3, 1, -2, 5]
    assert run_workers(abs, payloads, jobs=1) == [3, 1, 2, 5]
    assert run_workers(abs, payloads, jobs=2) == [3, 1, 2, 5]  # spawned processes, results in payload order
    assert run_workers(abs, [], jobs=2) == []


# ---------------------------------------------------------------------------------------------- floors, gate, probe
def test_gate_verdict_needs_every_check():
    from spatiallm_rgbb.bench.gate import gate_verdict

    cfg = BenchConfig.quick("unused")
    ok = gate_verdict(0.03, 0.7, 0.4, 0.2, cfg)
    assert ok["passed"] and all(ok["checks"].values())
    assert not gate_verdict(0.01, 0.7, 0.4, 0.2, cfg)["passed"]  # reads too little
    assert not gate_verdict(0.03, 0.5, 0.4, 0.2, cfg)["passed"]  # extents uncorrelated
    assert not gate_verdict(0.03, 0.7, 0.2, 0.2, cfg)["passed"]  # not above the constant floor
    assert not gate_verdict(None, 0.7, 0.4, 0.2, cfg)["passed"]


def test_extent_correlation_and_room_extent():
    from spatiallm_rgbb.bench.evaluate import extent_correlation, room_extent
    from spatiallm_rgbb.layout import Layout

    lay = Layout.from_text("wall_0=Wall(1,1,0,4,1,0,2.5,0.2)\nwall_1=Wall(4,1,0,4,3,0,2.5,0.2)")
    assert np.allclose(room_extent(lay), [3.0, 2.0]) and room_extent(Layout()) is None
    true = [np.array([3.0, 4.0]), np.array([5.0, 2.5]), np.array([6.0, 7.0])]
    assert extent_correlation([(t * 1.1, t) for t in true])["extent_corr"] == pytest.approx(1.0)
    constant = extent_correlation([(np.array([4.0, 4.0]), t) for t in true])
    assert constant["extent_corr"] is None and constant["extent_mae_m"] > 0  # a constant answer has no correlation


def test_probe_auc_and_ap_match_their_definitions():
    from spatiallm_rgbb.bench.probe import auc_score, average_precision

    rng = np.random.default_rng(0)
    y = rng.random(200) < 0.2
    s = rng.random(200) + 0.5 * y
    s[:20] = np.round(s[:20], 1)  # some ties
    pos, neg = s[y], s[~y]
    brute = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert auc_score(s, y) == pytest.approx(brute)
    order = np.argsort(-s, kind="mergesort")
    hits = y[order]
    ap = np.mean([hits[: i + 1].mean() for i in np.flatnonzero(hits)])
    assert average_precision(s, y) == pytest.approx(ap)
    assert auc_score(s, np.zeros(200, bool)) is None and average_precision(s, np.zeros(200, bool)) is None
    assert auc_score(y.astype(float), y) == pytest.approx(1.0)


def test_probe_targets_follow_the_layout_and_tokens_map_back_to_rows():
    from spatiallm_rgbb.bench.probe import TokenCapture, point_kinds, voxel_targets
    from spatiallm_rgbb.data import SceneRecord
    from spatiallm_rgbb.synth import SceneConfig, generate_scene

    scene = generate_scene(3, SceneConfig.tiny())
    kinds, opening = point_kinds(scene.points, scene.groups, scene.layout)
    n_walls, n_doors = len(scene.layout.walls), len(scene.layout.doors)
    inst = scene.instances
    is_door = (scene.groups == 3) & (inst >= n_walls) & (inst < n_walls + n_doors)
    assert np.array_equal(kinds == 1, is_door)  # door points: exactly the door instances of the generator
    assert np.array_equal(opening[scene.groups == 3], inst[scene.groups == 3] - n_walls)
    assert np.array_equal(kinds == 3, scene.groups == 1)
    cfg = BenchConfig.quick("unused")
    rec = SceneRecord("s", scene.points, scene.colors, scene.layout, scene.groups)
    vox = voxel_targets(rec, cfg)
    model, tok = build_reference_host("tiny", seed=0, point_overrides={"num_bins": cfg.num_bins})
    from spatiallm_rgbb.data.preprocess import preprocess_point_cloud

    rows = torch.as_tensor(preprocess_point_cloud(scene.points, scene.colors, groups=scene.groups,
                                                  num_bins=cfg.num_bins).point_cloud, dtype=torch.float32)
    assert len(rows) == len(vox["door"]) and vox["door"].any()
    cap = TokenCapture(model)
    ids = tok("<|point_start|><|point_pad|><|point_end|>", add_special_tokens=False, return_tensors="pt")["input_ids"]
    with torch.no_grad():
        model(input_ids=ids, point_clouds=rows[None, :, :9])
    tok_of_row = cap.token_of_row(len(rows))
    stride = 2 ** len(model.point_backbone.stride)
    cells = torch.div(rows[:, :3].long(), stride, rounding_mode="floor")
    for t in range(0, cap.tokens.shape[0], 7):  # every row of a token lies in that token's pooled cell
        assert len(torch.unique(cells[tok_of_row == t], dim=0)) == 1
    cap.remove()
    assert not model.point_proj._forward_pre_hooks and not model.point_backbone.enc._forward_hooks


def test_target_layout_narrows_the_answer():
    from spatiallm_rgbb.bench.prepare import target_layout
    from spatiallm_rgbb.layout import Layout

    text = "wall_0=Wall(1,1,0,4,1,0,2.5,0.2)\ndoor_0=Door(wall_0,2,1,1,0.9,2)\nbbox_0=Bbox(sofa,2,2,0.4,0,1,1,0.8)"
    lay = Layout.from_text(text)
    assert len(target_layout(lay, "arch").bboxes) == 0 and len(target_layout(lay, "arch").doors) == 1
    walls = target_layout(lay, "walls")
    assert len(walls.walls) == 1 and not walls.doors and not walls.bboxes and len(lay.bboxes) == 1
    with pytest.raises(ValueError, match="unknown benchmark target"):
        target_layout(lay, "rooms")


def test_python_m_bench_takes_the_kebab_case_spellings_too(capsys):
    from spatiallm_rgbb.bench.command import main

    with pytest.raises(SystemExit) as exc:  # parsed as --pretrain_steps (a bad value), not as an unknown flag
        main(["--quick", "--pretrain-steps", "x"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --pretrain_steps: invalid int value: 'x'" in err and "unrecognized" not in err
