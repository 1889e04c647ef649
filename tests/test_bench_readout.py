"""Tier 1 read-out (spatiallm_rgbb.bench.readout): set matching, decode -> layout text -> eval, augmentation and a
2-step end-to-end run writing the JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from spatiallm_rgbb.bench import BenchConfig
from spatiallm_rgbb.bench.readout import augment_rows, readout_fingerprint, run_readout, write_answers_as_layouts
from spatiallm_rgbb.bench.readout_head import (
    ReadoutHead, decode_sets, hungarian, layout_targets, match_openings, match_walls, perfect_output, set_loss,
)
from spatiallm_rgbb.data.dataset import training_layout_text
from spatiallm_rgbb.layout import Layout

ROOM = ("wall_0=Wall(1.0,1.0,0.0,5.0,1.0,0.0,2.6,0.2)\nwall_1=Wall(1.0,1.0,0.0,1.0,4.0,0.0,2.6,0.2)\n"
        "wall_2=Wall(5.0,1.0,0.0,5.0,4.0,0.0,2.6,0.2)\nwall_3=Wall(1.0,4.0,0.0,5.0,4.0,0.0,2.6,0.2)\n"
        "door_0=Door(wall_2,5.0,2.5,1.0,0.9,2.0)\nwindow_0=Window(wall_3,3.0,4.0,1.5,1.2,1.0)")
P4 = {"stride": [2, 2, 2], "enc_depths": [1, 1, 1, 1], "enc_channels": [16, 32, 64, 64],
      "enc_num_head": [1, 2, 4, 4], "enc_patch_size": [64, 64, 64, 64]}


def test_hungarian_finds_the_known_assignment():
    cost = np.array([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0], [9.0, 9.0, 9.0]])  # 4 slots, 3 targets
    rows, cols = hungarian(cost)
    assert dict(zip(rows.tolist(), cols.tolist())) == {0: 1, 1: 0, 2: 2}  # total 5 (the greedy 0 -> (1,1) gives 6)
    assert hungarian(np.zeros((3, 0)))[0].size == 0


def test_wall_and_opening_matching_on_a_hand_made_pair():
    target = layout_targets(Layout.from_text(ROOM))
    walls = torch.as_tensor(target.walls, dtype=torch.float32)
    geom = walls[[2, 0, 3, 1]].clone()
    geom[0] = geom[0, [2, 3, 0, 1, 4, 5]]  # slot 0 holds wall_2 with its corners in the other order
    geom = torch.cat([geom, torch.full((2, 6), 20.0)])  # two far-away spare slots
    out = {"wall_logit": torch.tensor([3.0, 3, 3, 3, -3, -3]), "wall_geom": geom}
    rows, cols = match_walls(out, walls)
    assert dict(zip(rows.tolist(), cols.tolist())) == {0: 2, 1: 0, 2: 3, 3: 1}
    ops = torch.as_tensor(target.openings, dtype=torch.float32)
    cls = torch.as_tensor(target.opening_class)
    logits = torch.tensor([[5.0, 0, 0], [0, 0, 5.0], [0, 5.0, 0]])  # slot 1 says window, slot 2 door
    out = {"open_logits": logits, "open_geom": torch.stack([ops[0] + 9, ops[1], ops[0]])}
    rows, cols = match_openings(out, ops, cls)
    assert dict(zip(rows.tolist(), cols.tolist())) == {2: 0, 1: 1}


def test_set_loss_reaches_the_head_through_the_matching():
    target = layout_targets(Layout.from_text(ROOM))
    head = ReadoutHead(16, wall_queries=6, opening_queries=4)
    out = head(torch.randn(30, 16), torch.rand(30, 3) * 5)
    loss, parts = set_loss(out, target)
    loss.backward()
    assert loss.item() > 0 and all(np.isfinite(list(parts.values())))
    assert head.queries.grad is not None and head.token_proj.weight.grad.abs().sum() > 0


def _eval_layout(tmp_path, gt: Layout, answer_layout: Layout, offset):
    from spatiallm_rgbb.bench.evaluate import evaluate_predictions

    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "s0.txt").write_text(gt.to_text() + "\n")
    meta = tmp_path / "meta.csv"
    meta.write_text("id,num_points\ns0,1000\n")
    moved = answer_layout.copy()
    moved.translate(offset)
    text = training_layout_text(moved, offset, 320)  # the answer an LLM host would write (bins, shifted frame)
    assert text.startswith("wall_0=Wall(") and "door_0=Door(wall_" in text and "window_0=Window(wall_" in text
    write_answers_as_layouts([text], [{"id": "s0", "offset": offset}], tmp_path / "pred", 320)
    return evaluate_predictions(meta, tmp_path / "gt", tmp_path / "pred")[0]


def test_a_perfect_prediction_decodes_to_layout_text_that_scores_f1_one(tmp_path):
    gt = Layout.from_text(ROOM)
    offset = np.array([0.4, 0.3, -0.05])
    shifted = gt.copy()
    shifted.translate(-offset)
    p = perfect_output(layout_targets(shifted))
    decoded = decode_sets(p["wall_prob"], p["wall_geom"], p["open_prob"], p["open_geom"], thickness=0.2)
    assert len(decoded.walls) == 4 and len(decoded.doors) == 1 and len(decoded.windows) == 1
    assert decoded.doors[0].wall_id == 2 and decoded.windows[0].wall_id == 3  # snapped to the right walls
    summary = _eval_layout(tmp_path, gt, decoded, offset)
    for key in ("wall_f1@0.25", "wall_f1@0.5", "door_f1@0.25", "door_f1@0.5", "window_f1@0.25", "window_f1@0.5",
                "corr_wall_f1@0.25", "corr_door_f1@0.5", "corr_window_f1@0.5"):
        assert summary[key] == pytest.approx(1.0), key
    assert summary["corr_opening_miss@0.25"] == 0.0


def test_an_opening_off_its_wall_snaps_to_the_nearest_wall_and_no_wall_drops_it():
    p = perfect_output(layout_targets(Layout.from_text(ROOM)))
    p["open_geom"][0, :2] = [4.7, 2.8]  # door centre 0.3 m inside the room, nearest wall_2 (x = 5)
    lay = decode_sets(p["wall_prob"], p["wall_geom"], p["open_prob"], p["open_geom"], thickness=0.2)
    assert lay.doors[0].wall_id == 2 and lay.doors[0].position_x == pytest.approx(5.0)
    assert lay.doors[0].position_y == pytest.approx(2.8)
    none = decode_sets(np.zeros(8), p["wall_geom"], p["open_prob"], p["open_geom"], thickness=0.2)
    assert not none.walls and not none.doors and not none.windows


def test_augmentation_moves_rows_and_targets_alike():
    lay = Layout.from_text(ROOM)
    target = layout_targets(lay)
    corners = np.array([[1.0, 1.0, 0.0], [5.0, 1.0, 0.0], [5.0, 4.0, 0.0], [1.0, 4.0, 0.0], [0.0, 0.0, 0.0],
                        [5.0, 2.5, 1.0]])  # 4 room corners, the frame origin, the door centre
    rows = torch.zeros(len(corners), 9)
    rows[:, 3:6] = torch.as_tensor(corners, dtype=torch.float32)
    rows[:, 0:3] = torch.floor(rows[:, 3:6] / 0.1)
    seen = set()
    for seed in range(12):
        rng = np.random.default_rng(seed)
        new_rows, new_t = augment_rows(rows, target, rng, 320)
        xy = new_rows[:, 3:5].numpy()
        ends = np.concatenate([new_t.walls[:, 0:2], new_t.walls[:, 2:4]])
        for k in range(4):  # every room corner is still a wall end
            assert np.min(np.abs(ends - xy[k]).sum(axis=1)) < 1e-4
        assert np.abs(new_t.openings[0, :2] - xy[5]).max() < 1e-4  # the door centre moved with its points
        assert (new_rows[:, 0:3] >= 0).all() and (new_rows[:, 0:3] <= 319).all()
        seen.add(round(float(new_t.walls[0, 2] - new_t.walls[0, 0]), 3))
    assert len(seen) > 1  # some draws rotated


def test_two_step_run_writes_the_json_report_and_plot(tmp_path):
    cfg = BenchConfig(out_dir=str(tmp_path / "out"), n_scenes=10, scene_preset="reading",
                      scene_overrides={"invisible_openings": True}, point_overrides=P4, llm_overrides={},
                      readout_steps=2, readout_seeds=(0, 1), readout_variants=("raw", "full"), jobs=1, threads=1)
    result = run_readout(cfg, device="cpu", log=lambda *_: None, command="test")
    path = tmp_path / "out" / "readout" / "readout.json"
    data = json.loads(path.read_text())
    assert set(data["readout"]) == {"raw", "full"}
    stats = data["readout"]["full"]["corr_door_f1@0.25"]
    assert set(stats) >= {"mean", "std", "seeds"} and stats["seeds"] == [0, 1]
    assert {"floor_constant", "floor_random"} <= set(data["floors"])
    assert data["honesty"] and all(c["verdict"] for c in data["honesty"])
    assert data["code_usage"]["full/seed0"]["code_stem_norm"] >= 0 and data["code_usage"]["raw/seed0"] is None
    assert (tmp_path / "out" / "readout" / "readout.md").read_text().startswith("# Tier 1")
    assert result["report"]["plot"] is None or (tmp_path / "out" / "readout" / "readout.png").is_file()
    # resumable: a second call reuses every cached run (same fingerprint) and trains nothing
    before = {p.name: p.stat().st_mtime for p in (tmp_path / "out" / "readout" / "runs").iterdir()}
    run_readout(cfg, device="cpu", log=lambda *_: None, report=False)
    assert {p.name: p.stat().st_mtime for p in (tmp_path / "out" / "readout" / "runs").iterdir()} == before
    assert readout_fingerprint(cfg) != readout_fingerprint(BenchConfig(**{**cfg.to_dict(), "readout_steps": 3}))
    # a report of a partial run: a missing (variant, seed) is listed, nothing trains
    more = BenchConfig(**{**cfg.to_dict(), "readout_seeds": (0, 1, 2)})
    partial = run_readout(more, device="cpu", log=lambda *_: None, train=False)
    assert partial["missing"] == ["raw/seed2", "full/seed2"] and partial["readout"]["raw"]["wall_f1@0.25"]["n"] == 2
    assert "UNFINISHED" in (tmp_path / "out" / "readout" / "readout.md").read_text()
