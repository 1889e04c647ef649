"""The console script: every command registered and importable, shared conventions, top-level errors; the quickstart."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import warnings

import pytest

from spatiallm_rgbb import cli
from spatiallm_rgbb.cliutils import (
    MissingDependency,
    apply_conventions,
    convention_problems,
    require,
    strip_markup,
)


def _choices(parser):
    return next(a for a in parser._actions if a.dest == "command").choices


@pytest.mark.parametrize("cmd", cli.COMMANDS, ids=[c.name for c in cli.COMMANDS])
def test_every_registered_command_imports_and_its_help_works(cmd, capsys):
    register, run = cli.load_command(cmd)
    assert callable(register) and callable(run)
    with pytest.raises(SystemExit) as info:
        cli.main([cmd.name, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: spatiallm-rgbb {cmd.name}")
    parser = cli.build_parser([cmd.name])
    assert convention_problems(_choices(parser)[cmd.name]) == []


def test_top_level_help_lists_every_command_without_importing_them(capsys):
    assert cli.main([]) == 2
    err = capsys.readouterr().err
    assert "usage: spatiallm-rgbb" in err
    for cmd in cli.COMMANDS:
        assert cmd.name in err
    parser = cli.build_parser([])
    assert set(_choices(parser)) == {c.name for c in cli.COMMANDS}
    assert {"quickstart", "colorize", "infer", "eval", "control-eval", "bench", "synth"} <= set(
        _choices(parser))


def test_help_does_not_import_torch_heavy_command_modules():
    code = ("import sys, spatiallm_rgbb.cli as c; c.build_parser([]); "
            "heavy = [m for m in ('spatiallm_rgbb.infer', 'spatiallm_rgbb.bench.command', 'spatiallm_rgbb.eval.command',"
            " 'spatiallm_rgbb.quickstart', 'spatiallm_rgbb.data.colorize') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("name", ["colorize", "infer", "bench", "synth", "visualize", "eval"])
def test_a_commands_help_does_not_import_torch(name):
    """A command's ``--help`` imports its parser only: no torch / transformers (seconds on a busy machine)."""
    code = (f"import sys, spatiallm_rgbb.cli as c\ntry:\n    c.main([{name!r}, '--help'])\nexcept SystemExit as e:\n"
            "    assert e.code == 0, e.code\n"
            "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules), file=sys.stderr)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith(f"usage: spatiallm-rgbb {name}") and run.stderr.strip().endswith("[]"), run.stderr


def test_a_missing_command_module_is_an_error_not_skipped(capsys):
    ghost = cli.Command("ghost", "spatiallm_rgbb.no_such_module", "a command whose module is not installed")
    with pytest.raises(cli.CommandImportError, match="ghost.*spatiallm_rgbb.no_such_module"):
        cli.load_command(ghost)
    with pytest.raises(cli.CommandImportError, match="ghost"):
        cli.build_parser(["ghost"], commands=(*cli.COMMANDS, ghost))
    half = cli.Command("half", "spatiallm_rgbb.cliutils", "a module without the functions")
    with pytest.raises(cli.CommandImportError, match="register"):
        cli.load_command(half)


def _fake_commands(exc):
    """A command list with one extra command 'boom' (a real module: this test file's helpers) raising ``exc``."""
    mod = type(sys)("rgbb_boom_cmd")

    def register(subparsers):
        p = subparsers.add_parser("boom", help="raise")
        p.add_argument("--what", default="x", help="anything")
        return p

    def run(args):
        raise exc

    mod.register, mod.run = register, run
    sys.modules["rgbb_boom_cmd"] = mod
    return (cli.Command("boom", "rgbb_boom_cmd", "raise"),)


@pytest.mark.parametrize("exc, code, text", [
    (ValueError("scene.ply: 3 of 10 points\nhave NaN"), 2, "spatiallm-rgbb boom: error: scene.ply: 3 of 10 points have NaN"),
    (FileNotFoundError(2, "No such file or directory", "x.ply"), 2, "x.ply"),
    (MissingDependency("reading PLY needs open3d; install it with: pip install spatiallm-rgbb[io]"), 2,
     "pip install spatiallm-rgbb[io]"),
    (ModuleNotFoundError("No module named 'rerun'", name="rerun"), 2, "pip install spatiallm-rgbb[viz]"),
    (RuntimeError("boom"), 1, "unexpected RuntimeError: boom (rerun with --debug"),
])
def test_errors_are_one_line_without_traceback(monkeypatch, capsys, exc, code, text):
    monkeypatch.setattr(cli, "COMMANDS", _fake_commands(exc))
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    assert cli.main(["boom"]) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "error:" in lines[0] and text in lines[0], err


def test_debug_shows_the_traceback(monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", _fake_commands(RuntimeError("boom")))
    with pytest.raises(RuntimeError, match="boom"):
        cli.main(["boom", "--debug"])
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    with pytest.raises(RuntimeError, match="boom"):
        cli.main(["boom"])


def test_conventions_snake_case_shown_kebab_case_hidden_alias():
    p = argparse.ArgumentParser(prog="x")
    p.add_argument("--pred_dir", required=True, help="predictions (``*.txt``), see :func:`spatiallm_rgbb.eval`")
    p.add_argument("--points-per-m2", type=float, default=300.0, help="surface density")
    p.add_argument("--tiny", action="store_true", help="small scenes")
    apply_conventions(p)
    assert p.parse_args(["--pred-dir", "a", "--points_per_m2", "5"]).pred_dir == "a"
    assert p.parse_args(["--pred_dir", "a", "--points-per-m2", "5"]).points_per_m2 == 5.0
    text = p.format_help()
    assert "--pred_dir" in text and "--pred-dir" not in text
    assert "--points_per_m2" in text and "--points-per-m2" not in text
    assert "(default: 300.0)" in text and "``" not in text and ":func:" not in text
    assert "(default: False)" not in text
    assert convention_problems(p) == []
    q = argparse.ArgumentParser(prog="y")
    q.add_argument("--no-help")
    q.add_argument("--marked", help="see ``x``")
    problems = convention_problems(q)
    assert any("--no-help has no help text" in x for x in problems)
    assert any("--no-help is shown in kebab-case" in x for x in problems)
    assert any("reST markup" in x for x in problems)
    assert strip_markup(":class:`~a.B` and ``c``") == "B and c"


def test_require_names_the_extra():
    assert require("json", "testing").dumps([]) == "[]"
    with pytest.raises(MissingDependency, match=r"pip install spatiallm-rgbb\[viz\]"):
        require("rerun_not_installed_xyz", "the viewer", extra="viz")


def test_python_dash_m_runs_the_cli():
    proc = subprocess.run([sys.executable, "-m", "spatiallm_rgbb", "--version"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.startswith("spatiallm-rgbb ")
    proc = subprocess.run([sys.executable, "-m", "spatiallm_rgbb", "colorize", "--pcd", "missing.ply", "--layout",
                           "missing.txt", "--out", "o.ply"], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "error:" in proc.stderr and "missing.ply" in proc.stderr


@pytest.mark.slow
def test_quickstart_trains_generates_reloads_and_cleans_up(capsys):
    from spatiallm_rgbb.quickstart import QUICKSTART_LAMBDAS, run_quickstart

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = run_quickstart(None, steps=2)
    out = capsys.readouterr().out
    assert not [w for w in caught if issubclass(w.category, UserWarning)], [str(w.message) for w in caught]
    for k, v in QUICKSTART_LAMBDAS.items():
        assert f"{k} {v}" in out
    assert len(result["history"]) == 2
    assert all(set(r) == {"loss", "loss_ar", "loss_ratio", "loss_budget", "entropy"} for r in result["history"])
    lr, lb, le = (QUICKSTART_LAMBDAS[k] for k in ("lambda_ratio", "lambda_budget", "lambda_entropy"))
    for r in result["history"]:  # each printed step adds up: loss = L_AR + l_r ratio + l_b budget - l_e entropy
        assert r["loss"] == pytest.approx(r["loss_ar"] + lr * r["loss_ratio"] + lb * r["loss_budget"] - le * r["entropy"],
                                          rel=1e-5)
        assert r["loss_ratio"] >= 0 and 0 <= r["loss_budget"] <= 2 and 0 < r["entropy"] <= math.log(3) + 1e-6
    assert result["history"][0] != result["history"][1]  # the steps trained something
    assert isinstance(result["generated"], str) and f"step 2: loss {result['history'][1]['loss']:.4f}" in out
    assert result["reload_max_abs_diff"] == 0.0
    assert result["adapter_files"] == ["README.md", "rgbb_adapter.safetensors", "rgbb_config.json"]
    from pathlib import Path

    assert not Path(result["adapter_dir"]).parent.exists()  # the temporary folder is gone


def test_warnings_are_one_line_and_keep_a_progress_bar_intact(monkeypatch, capsys):
    mod = type(sys)("rgbb_warn_cmd")

    def register(subparsers):
        return subparsers.add_parser("warn", help="warn inside a progress bar")

    def run(args):
        from tqdm import tqdm

        for i in tqdm(range(3), file=sys.stderr):
            warnings.warn(f"scene {i}: something\nto note", UserWarning)
        return 0

    mod.register, mod.run = register, run
    monkeypatch.setitem(sys.modules, "rgbb_warn_cmd", mod)
    monkeypatch.setattr(cli, "COMMANDS", (cli.Command("warn", "rgbb_warn_cmd", "warn"),))
    assert cli.main(["warn"]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if "warning:" in ln]
    assert lines == [f"warning: scene {i}: something to note" for i in range(3)], err
    assert "UserWarning" not in err and ".py:" not in err


@pytest.mark.slow
def test_quickstart_save_model_is_a_ready_infer_folder(tmp_path, capsys):
    """``quickstart --save_model DIR`` writes what ``infer -m DIR`` takes as it is (host, tokenizer, code template,
    rgbb_adapter/, the room), and the command it prints runs."""
    pytest.importorskip("open3d")
    import shlex

    from spatiallm_rgbb.quickstart import run_quickstart

    folder = tmp_path / "qs"
    run_quickstart(None, steps=1, save_model=str(folder))
    out = capsys.readouterr().out
    assert {"config.json", "model.safetensors", "tokenizer.json", "code_template.txt", "rgbb_adapter",
            "room.ply"} <= {p.name for p in folder.iterdir()}
    line = next(ln for ln in out.splitlines() if "spatiallm-rgbb infer" in ln)
    argv = shlex.split(line.split("spatiallm-rgbb ", 1)[1].split(" (")[0])
    assert argv[0] == "infer"
    argv = [a if a != "64" else "8" for a in argv[1:]] + ["--greedy", "--device", "cpu"]
    assert cli.main(["infer", *argv]) == 0
    assert (folder / "room_pred.txt").is_file()
