"""``benchmarks/frozen_tower_code.py`` end to end on a few tiny scenes: with the encoder frozen, no encoder parameter
moves in any arm, the code columns stay at their start with ``train_code_stem=False`` (and "auto") and move with
True."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "frozen_tower_code.py"


def _script():
    spec = importlib.util.spec_from_file_location("frozen_tower_code", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_frozen_tower_arms_keep_the_encoder_and_only_trained_code_columns_move(tmp_path):
    mod = _script()
    data, out = tmp_path / "data", tmp_path / "out"
    argv = ["--data", str(data), "--out", str(out), "--generate", "--scenes", "12", "--pretrain_steps", "2",
            "--steps", "2", "--seeds", "0", "--train_scenes", "2", "--test_scenes", "2", "--log_every", "1",
            "--arms", "raw", "code_fixed", "code_trained", "code_auto"]
    assert mod.main(argv) == 0
    runs = out / "runs"
    state = torch.load(runs / "pretrain_seed0.pt")
    from spatiallm_rgbb.bench.config import BenchConfig
    from spatiallm_rgbb.bench.hosts import build_host
    from spatiallm_rgbb.bench.prepare import load_tokenizer
    from code_start import READING_P4  # put on sys.path by the script

    scratch = build_host("sonata", load_tokenizer(out), BenchConfig(out_dir=str(out), point_overrides=READING_P4), 0)
    assert any(not torch.equal(v, state[k]) for k, v in scratch.point_backbone.state_dict().items())  # pretrained

    arm = {a: json.loads((runs / f"{a}_seed0.json").read_text())
           for a in ("raw", "code_fixed", "code_trained", "code_auto")}
    for a, r in arm.items():
        assert r["encoder_trainable"] == 0 and r["encoder_params_max_change"] == 0.0, a
        assert r["scores"]["door"]["auc"] is not None and r["s_per_step"] > 0
    fixed, trained = arm["code_fixed"], arm["code_trained"]
    assert not fixed["code_stem_requires_grad"] and fixed["code_stem_max_change"] == 0.0
    assert fixed["code_stem_norm_start"] == fixed["code_stem_norm_end"] > 0
    assert trained["code_stem_requires_grad"] and trained["code_stem_max_change"] > 0
    assert trained["code_stem_norm_start"] == fixed["code_stem_norm_start"]  # the same seeded start
    auto = arm["code_auto"]  # train_code_stem="auto" beside a frozen encoder: as code_fixed
    assert not auto["code_stem_requires_grad"] and auto["code_stem_max_change"] == 0.0
    assert auto["scores"] == fixed["scores"]

    result = json.loads((out / "frozen_tower_code.json").read_text())
    assert set(result["table"]) == {"pretrain", "raw", "code_fixed", "code_trained", "code_auto"}
    diff = result["paired"]["code_trained - code_fixed"]["door"]
    assert diff["seeds"] == [0] and diff["mean"] == diff["diffs"][0]
    assert "| code_fixed |" in (out / "frozen_tower_code.md").read_text()
    stamp = (runs / "code_trained_seed0.json").stat().st_mtime_ns
    assert mod.main(argv) == 0  # resumes: finished runs are reused
    assert (runs / "code_trained_seed0.json").stat().st_mtime_ns == stamp
