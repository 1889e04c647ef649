"""Tier 2 of the evidence (bench/fresh.py, bench/llm.py) and the GPU command's tiny CPU path (issue 19)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from spatiallm_rgbb.bench.fresh import FreshScenes, augment_scene, augmentation_params, transform_layout
from spatiallm_rgbb.bench.prepare import prepare_tokenizer
from spatiallm_rgbb.data.oracle import oracle_groups
from spatiallm_rgbb.synth import SceneConfig
from spatiallm_rgbb.synth.scene import generate_scene

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tokenizer(tmp_path_factory):
    return prepare_tokenizer(tmp_path_factory.mktemp("tok"))


def _reading():
    return SceneConfig.reading().replace(invisible_openings=True)


def test_fresh_scenes_differ_step_to_step_and_repeat_per_stream(tokenizer):
    ds = FreshScenes(tokenizer, _reading(), "arch", 320, stream_seed=7)
    it = iter(ds)
    first = [next(it) for _ in range(3)]
    for a, b in zip(first, first[1:]):
        assert a["point_clouds"].shape != b["point_clouds"].shape or not np.allclose(a["point_clouds"], b["point_clouds"])
        assert a["labels"].tolist() != b["labels"].tolist()
    again = next(iter(FreshScenes(tokenizer, _reading(), "arch", 320, stream_seed=7)))
    assert np.array_equal(again["point_clouds"].numpy(), first[0]["point_clouds"].numpy())  # one stream per seed
    other = next(iter(FreshScenes(tokenizer, _reading(), "arch", 320, stream_seed=8)))
    assert other["labels"].tolist() != first[0]["labels"].tolist()
    raw = ds.with_code("none").sample(0)
    assert raw["point_clouds"].shape[1] == 9 and first[0]["point_clouds"].shape[1] == 12
    assert np.array_equal(raw["point_clouds"].numpy(), first[0]["point_clouds"][:, :9].numpy())
    assert raw["labels"].tolist() == first[0]["labels"].tolist()


def test_fresh_scenes_workers_split_the_stream(tokenizer, monkeypatch):
    import torch

    ds = FreshScenes(tokenizer, _reading(), "arch", 320, stream_seed=3)
    seen = []
    monkeypatch.setattr(ds, "sample", lambda i: seen.append(i) or {"i": i})
    for wid in (0, 1):
        monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda wid=wid: type("W", (), {"id": wid, "num_workers": 2}))
        it = iter(ds)
        [next(it) for _ in range(3)]
    assert seen == [0, 2, 4, 1, 3, 5]  # no index twice across workers


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_augmentation_keeps_the_code_on_its_points_and_the_layout_on_the_points(k):
    scene = generate_scene(11, SceneConfig.tiny().replace(invisible_openings=True))
    params = {"k": k, "scale": 1.2, "shift": np.array([0.7, -0.4, 0.0])}
    pts, lay = augment_scene(scene.points, scene.layout, params)
    assert pts.shape == scene.points.shape
    # the map itself: a quarter turn per k, scale, shift
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k]
    expect = 1.2 * np.stack([c * scene.points[:, 0] - s * scene.points[:, 1],
                             s * scene.points[:, 0] + c * scene.points[:, 1], scene.points[:, 2]], 1) + [0.7, -0.4, 0.0]
    np.testing.assert_allclose(pts, expect, atol=1e-4)
    # the layout moved with the points: the oracle code from (augmented points, augmented layout) is the code of
    # the original scene, exactly for a rigid map; with a scale the oracle's absolute tolerances (3 cm box margin,
    # wall thickness band) do not scale, hence the tolerance there
    before = oracle_groups(scene.points, scene.layout)
    rigid = {"k": k, "scale": 1.0, "shift": params["shift"]}
    assert np.mean(oracle_groups(*augment_scene(scene.points, scene.layout, rigid)) == before) > 0.9995
    assert np.mean(oracle_groups(pts, lay) == before) > 0.99
    for w0, w1 in zip(scene.layout.walls, lay.walls):
        assert math.isclose(w1.height, 1.2 * w0.height) and math.isclose(math.hypot(w1.bx - w1.ax, w1.by - w1.ay),
                                                                         1.2 * w0.length, rel_tol=1e-9)
    for b0, b1 in zip(scene.layout.bboxes, lay.bboxes):
        turn = (b1.angle_z - b0.angle_z - k * math.pi / 2) / (2 * math.pi)
        assert abs(turn - round(turn)) < 1e-9 and -math.pi < b1.angle_z <= math.pi
    # the answer a sample carries is the augmented layout's, and scale 1 / no turn / no shift is the identity
    same = transform_layout(scene.layout, 0, 1.0, [0, 0, 0])
    assert same.to_text() == scene.layout.to_text()


def test_augmentation_params_draws():
    rng = np.random.default_rng(0)
    draws = [augmentation_params(rng) for _ in range(200)]
    assert {d["k"] for d in draws} == {0, 1, 2, 3}
    assert all(0.75 <= d["scale"] <= 1.25 and d["shift"][2] == 0 for d in draws)
    none = augmentation_params(rng, rotate=False, scale_range=None, translate_m=0.0)
    assert none["k"] == 0 and none["scale"] == 1.0 and not none["shift"].any()


def test_random_code_keeps_counts_and_points(tokenizer):
    ds = FreshScenes(tokenizer, _reading(), "arch", 320, stream_seed=5)
    sem, rnd = ds.record(0), ds.with_code("random").record(0)
    assert np.array_equal(sem.points, rnd.points)
    assert np.array_equal(np.bincount(sem.groups, minlength=4), np.bincount(rnd.groups, minlength=4))
    assert not np.array_equal(sem.groups, rnd.groups)


def _load_script():
    spec = importlib.util.spec_from_file_location("evidence_gpu", ROOT / "benchmarks" / "evidence_gpu.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_tier2_two_steps_through_the_gpu_command_on_cpu(tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    script = _load_script()
    out = tmp_path / "gpu"
    assert script.main(["--tiny", "--device", "cpu", "--tier2_only", "--out", str(out), "--work",
                        str(tmp_path / "work")]) == 0
    ev = json.loads((out / "evidence.json").read_text())
    assert ev["device_name"].startswith("cpu") and ev["tier1"]["status"].startswith("not run")
    llm = json.loads((out / "llm.json").read_text())
    assert set(llm) >= {"gate", "llm", "floors", "config", "machine", "wall_time_s"}
    assert set(llm["llm"]) == {"raw", "rgbb_noshift"}
    entry = llm["llm"]["raw"]["wall_gap"]
    assert set(entry) >= {"mean", "std", "seeds"} and entry["seeds"] == [0]
    assert set(llm["gate"]["checks"]) == {"wall_gap", "extent_corr", "wall_f1_corrected"}
    assert llm["llm"]["rgbb_noshift"]["code_stem_norm"]["mean"] is not None
    assert llm["arms"][0]["scenes_seen"] == 2
    assert (out / "llm.md").read_text().startswith("# Tier 2")
    # a rerun reuses the finished arms (and the warm start)
    assert script.main(["--tiny", "--device", "cpu", "--tier2_only", "--out", str(out), "--work",
                        str(tmp_path / "work")]) == 0
    again = json.loads((out / "llm.json").read_text())
    assert again["llm"]["raw"]["final_loss"] == llm["llm"]["raw"]["final_loss"]
