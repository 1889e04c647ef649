"""The evidence report assembler: parts found are carried into results.json / results.md, missing ones say so."""

from __future__ import annotations

import json

from spatiallm_rgbb.bench.evidence import assemble, main


def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data) if not isinstance(data, str) else data, encoding="utf-8")


def test_found_parts_are_carried_and_missing_parts_are_reported_not_run(tmp_path):
    readout = {"door_f1c@0.25": {"mean": 0.4, "std": 0.1, "seeds": [0, 1, 2]}}
    _write(tmp_path / "readout" / "readout.json", {"readout": {"rgbb_noshift": readout}, "floors": {"constant": {}},
                                                   "honesty": [{"a": "rgbb_noshift", "b": "raw", "beyond": True}]})
    _write(tmp_path / "readout" / "readout.md", "# Tier 1 title\n\n## Table\n\n| a |\n|---|\n| 1 |\n")
    _write(tmp_path / "probe" / "probe.json", {
        "targets": {"door": {"raw": {"auc_mean": 0.7, "auc_std": 0.01, "ap_mean": 0.1, "ap_std": 0.0, "seeds": [0],
                                     "auc": [0.7], "ap": [0.1]}}},
        "code_usage": {"rgbb": {"code_stem_norm_start": 1.0, "code_stem_norm": 1.5, "code_stem_share_start": 0.9,
                                "code_stem_share": 1.1, "seeds": [0], "steps": 10}},
        "plugin_defaults": {"code_init": "linear", "plugin_lr": 1e-3, "plugin_lr_ratio": None}})
    result = assemble(tmp_path)
    assert result["readout"] == {"rgbb_noshift": readout}
    assert result["readout_honesty"][0]["beyond"] is True
    assert result["probe"] == {"door": {"raw": {"auc_mean": 0.7, "auc_std": 0.01, "ap_mean": 0.1, "ap_std": 0.0,
                                                "seeds": [0]}}}
    assert result["code_usage"]["probe"]["rgbb"]["code_stem_share"] == 1.1
    assert result["gate"] is None and result["llm"] is None
    assert {k: v["found"] for k, v in result["parts"].items()} == {
        "code_start": False, "probe": True, "readout": True, "llm": False, "gpu": False}

    assert main([str(tmp_path), "--probe_command", "python x.py"]) == 0
    md = (tmp_path / "results.md").read_text(encoding="utf-8")
    assert "Tier 1 title" not in md and "### Table" in md  # the part's title dropped, its headings one level down
    assert "| door | 0.700 ± 0.010 |" in md and "1.000 -> 1.500" in md and "`python x.py`" in md
    # the sections with no part say so, and the GPU section says why
    assert md.count("Not run") == 3 and "no accelerator" in md
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["readout"] == {"rgbb_noshift": readout}
    assert (tmp_path / "plots" / "probe.png").stat().st_size > 0
