"""The console script wiring and the quickstart (the README's main command)."""

from __future__ import annotations

import pytest

from spatiallm_rgbb import cli


def test_every_command_is_registered():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = set(sub.choices)
    assert {"quickstart", "colorize", "eval", "control-eval"} <= names, names


def test_no_command_prints_help_and_fails(capsys):
    assert cli.main([]) == 2
    assert "usage: spatiallm-rgbb" in capsys.readouterr().out


@pytest.mark.slow
def test_quickstart_trains_generates_and_reloads_identically(tmp_path):
    from spatiallm_rgbb.quickstart import run_quickstart

    result = run_quickstart(str(tmp_path), steps=2, verbose=False)
    assert len(result["history"]) == 2
    assert all(set(r) == {"loss", "loss_ar", "loss_ratio", "loss_budget", "entropy"} for r in result["history"])
    assert result["reload_max_abs_diff"] == 0.0
    assert sorted(p.name for p in (tmp_path / "adapter").iterdir()) == ["README.md", "rgbb_adapter.safetensors", "rgbb_config.json"]
