"""Tier 2 of the evidence (bench/fresh.py, bench/llm.py) and the GPU command's tiny CPU path (issue 19)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from spatiallm_rgbb.bench.fresh import FreshScenes
from spatiallm_rgbb.bench.prepare import prepare_tokenizer
from spatiallm_rgbb.synth import SceneConfig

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


def _answer_layout(tokenizer, sample, num_bins):
    """The sample's answer as a metric layout in the shifted frame of its rows."""
    from spatiallm_rgbb.layout import Layout

    text = tokenizer.decode(sample["labels"][sample["labels"] != -100], skip_special_tokens=True)
    return Layout.from_text(text).undiscretize(num_bins)


def _near_fraction(rows, layout, group, tol):
    """Share of the rows coded ``group`` (2 wall, 3 opening) lying on a wall / in an opening of ``layout``."""
    from spatiallm_rgbb.codes import codes_to_groups

    g = codes_to_groups(rows[:, 9:12].numpy())
    p = rows[g == group][:, 3:6].numpy().astype(float)
    assert len(p) > 0
    ok = np.zeros(len(p), dtype=bool)
    items = list(layout.walls) if group == 2 else list(layout.doors) + list(layout.windows)
    for it in items:
        wall = it if group == 2 else layout.wall_of(it)
        a, b = np.array([wall.ax, wall.ay]), np.array([wall.bx, wall.by])
        d = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        rel = p[:, :2] - a
        along, normal = rel @ d, np.abs(rel @ np.array([-d[1], d[0]]))
        on_line = normal <= wall.thickness / 2 + tol
        if group == 2:
            ends = wall.thickness / 2 + tol  # wall points run past the end points by half the thickness
            ok |= on_line & (along >= -ends) & (along <= np.linalg.norm(b - a) + ends)
        else:
            c = (np.array([it.position_x, it.position_y]) - a) @ d
            ok |= on_line & (np.abs(along - c) <= it.width / 2 + tol) & (np.abs(p[:, 2] - it.position_z) <= it.height / 2 + tol)
    return ok.mean()


def test_augmentation_keeps_the_code_on_its_points_and_the_layout_on_the_points(tokenizer):
    """Every wall-coded / opening-coded voxel of an augmented sample lies on a wall / in an opening of the sample's
    own answer (invisible openings: only the code marks them), and the augmentation does change the samples."""
    bins = 1280  # 2.5 cm bins: the answer's discretization stays well inside the tolerance
    aug = FreshScenes(tokenizer, _reading(), "arch", bins, stream_seed=21)
    plain = FreshScenes(tokenizer, _reading(), "arch", bins, stream_seed=21, augment=False)
    crossed = []
    for i in range(4):
        s_aug, s_plain = aug.sample(i), plain.sample(i)
        for s in (s_aug, s_plain):
            lay = _answer_layout(tokenizer, s, bins)
            assert _near_fraction(s["point_clouds"], lay, 2, 0.06) > 0.995
            assert _near_fraction(s["point_clouds"], lay, 3, 0.06) > 0.995
        assert _answer_layout(tokenizer, s_aug, bins).to_text() != _answer_layout(tokenizer, s_plain, bins).to_text()
        # the check can fail: the augmented points against the un-augmented answer
        crossed.append(_near_fraction(s_aug["point_clouds"], _answer_layout(tokenizer, s_plain, bins), 3, 0.06))
    assert min(crossed) < 0.5
    assert aug.sample(2)["labels"].tolist() == aug.sample(2)["labels"].tolist()  # draws fixed per (stream, index)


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


def test_tiers_1_and_2_through_the_gpu_command_on_cpu(tmp_path, monkeypatch):
    """The GPU command's own code path at tiny size: tier 1 (2 read-out steps) and tier 2 (2 LLM steps per arm)."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    script = _load_script()
    out = tmp_path / "gpu"
    assert script.main(["--tiny", "--device", "cpu", "--out", str(out), "--work", str(tmp_path / "work")]) == 0
    ev = json.loads((out / "evidence.json").read_text())
    assert ev["device_name"].startswith("cpu")
    if script.find_readout() is not None:
        assert ev["tier1"]["status"] == "ok" and set(ev["tier1"]["result"]["readout"]) == {"raw", "rgbb_noshift"}
    else:
        assert ev["tier1"]["status"].startswith("not run")
    llm = json.loads((out / "llm.json").read_text())
    assert set(llm) >= {"gate", "llm", "floors", "config", "machine", "wall_time_s"}
    assert set(llm["llm"]) == {"raw", "rgbb_noshift"}
    entry = llm["llm"]["raw"]["wall_gap"]
    assert set(entry) >= {"mean", "std", "seeds"} and entry["seeds"] == [0]
    assert set(llm["gate"]["checks"]) == {"wall_gap", "extent_corr", "wall_f1_corrected"}
    assert llm["llm"]["rgbb_noshift"]["code_stem_norm"]["mean"] is not None
    assert llm["arms"][0]["scenes_seen"] == 2
    assert (out / "llm.md").read_text().startswith("# Tier 2")
    # a rerun would reuse the finished arms: they are found under this config's fingerprint
    from spatiallm_rgbb.bench.llm import LLMConfig, load_arm

    cfg = LLMConfig.from_dict(llm["config"])
    assert load_arm(cfg, "raw", 0)["metrics"]["final_loss"] == llm["llm"]["raw"]["final_loss"]["mean"]
    assert load_arm(LLMConfig.from_dict({**llm["config"], "steps": 3}), "raw", 0) is None
