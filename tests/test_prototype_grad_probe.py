"""``benchmarks/prototype_grad_probe.py`` end to end on a few tiny scenes: with the encoder training, ``shift_auto``
runs the class-filtered passes with autograd and ``shift_never`` without (counted by a pre-hook on the point
backbone); the report and the paired differences are written and finished runs are reused."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "prototype_grad_probe.py"


def _script():
    spec = importlib.util.spec_from_file_location("prototype_grad_probe", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(autouse=True)
def _fresh_scene_cache():
    """The script shares ``code_start``'s module-level scene / tokenizer cache with the other scripts' tests in this
    process: start and leave it empty so each test reads its own scenes and tokenizer."""
    def clear():
        mod = sys.modules.get("code_start")
        if mod is not None:
            mod._SCENES.clear()

    clear()
    yield
    clear()


def test_prototype_grad_probe_runs_the_filtered_passes_with_and_without_autograd(tmp_path):
    mod = _script()
    data, out = tmp_path / "data", tmp_path / "out"
    argv = ["--data", str(data), "--out", str(out), "--generate", "--scenes", "12", "--steps", "2", "--seeds", "0",
            "--host_lrs", "1e-3", "--train_scenes", "2", "--test_scenes", "2", "--log_every", "1"]
    assert mod.main(argv) == 0
    runs = out / "runs"
    arm = {a: json.loads((runs / f"lr0.001_{a}_seed0.json").read_text()) for a in mod.ARMS}
    for a, r in arm.items():
        assert r["scores"]["door"]["auc"] is not None and r["s_per_step"] > 0, a
    # the main pass always runs with autograd; the filtered passes (the shift's only) follow prototype_grad
    assert arm["raw"]["backbone_calls"] == {"grad": 1, "no_grad": 0}
    assert arm["noshift"]["backbone_calls"] == {"grad": 1, "no_grad": 0}
    auto, never = arm["shift_auto"]["backbone_calls"], arm["shift_never"]["backbone_calls"]
    assert auto["grad"] > 1 and auto["no_grad"] == 0
    assert never["grad"] == 1 and never["no_grad"] == auto["grad"] - 1
    assert arm["shift_auto"]["prototype_grad_resolved"] == "auto"
    assert arm["shift_never"]["prototype_grad_resolved"] == "never"
    assert arm["shift_never"]["code_stem_norm_start"] == arm["shift_auto"]["code_stem_norm_start"]  # same start

    result = json.loads((out / "prototype_grad_probe.json").read_text())
    assert set(result["table"]["0.001"]) == set(mod.ARMS)
    diff = result["paired"]["0.001"]["shift_never - shift_auto"]["door"]
    assert diff["seeds"] == [0] and diff["auc_mean"] == diff["auc_diffs"][0]
    assert "| 0.001 | shift_never |" in (out / "prototype_grad_probe.md").read_text()
    stamp = (runs / "lr0.001_shift_never_seed0.json").stat().st_mtime_ns
    assert mod.main(argv) == 0  # resumes: finished runs are reused
    assert (runs / "lr0.001_shift_never_seed0.json").stat().st_mtime_ns == stamp
