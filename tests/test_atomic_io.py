"""Crash-safe writes (spatiallm_rgbb.atomic_io): old-or-new after an error or a SIGKILL at any moment."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spatiallm_rgbb import atomic_io
from spatiallm_rgbb.atomic_io import (
    atomic_directory,
    atomic_file,
    atomic_write_json,
    atomic_write_text,
    recover_directory,
)


def test_write_text_replaces_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_error_inside_keeps_old_content(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(target) as f:
            f.write("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_missing_folder_and_folder_target_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write_text(tmp_path / "nope" / "x.txt", "a")
    with pytest.raises(IsADirectoryError, match="is a folder"):
        atomic_write_text(tmp_path, "a")
    with pytest.raises(ValueError, match="mode"):
        with atomic_file(tmp_path / "x", "a"):
            pass


def test_json_refuses_nan(tmp_path):
    with pytest.raises(ValueError):
        atomic_write_json(tmp_path / "x.json", {"a": float("nan")})
    assert not (tmp_path / "x.json").exists()
    atomic_write_json(tmp_path / "x.json", {"a": 1})
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": 1}


def test_file_mode_kept_on_replace(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    os.chmod(target, 0o640)
    atomic_write_text(target, "new")
    assert (target.stat().st_mode & 0o777) == 0o640


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two-renames"])
def test_directory_swap_keeps_foreign_entries(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(atomic_io, "_renameat2_exchange", lambda a, b: False)
    target = tmp_path / "adapter"
    target.mkdir()
    (target / "a.json").write_text("old-a")
    (target / "user_notes.txt").write_text("mine")
    (target / "sub").mkdir()
    (target / "sub" / "x").write_text("x")
    with atomic_directory(target) as tmp:
        (tmp / "a.json").write_text("new-a")
    assert (target / "a.json").read_text() == "new-a"
    assert (target / "user_notes.txt").read_text() == "mine"
    assert (target / "sub" / "x").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapter"]


def test_directory_error_keeps_old(tmp_path):
    target = tmp_path / "adapter"
    target.mkdir()
    (target / "a.json").write_text("old")
    with pytest.raises(KeyError):
        with atomic_directory(target) as tmp:
            (tmp / "a.json").write_text("new")
            raise KeyError("boom")
    assert (target / "a.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adapter"]


def test_recover_directory_after_kill_between_renames(tmp_path):
    target = tmp_path / "adapter"
    old = tmp_path / ".adapter.rgbb-old-abc"
    old.mkdir()
    (old / "a.json").write_text("old")
    assert recover_directory(target) == target
    assert (target / "a.json").read_text() == "old"
    assert recover_directory(target) is None


_WRITER = r"""
import sys, time
from pathlib import Path
from spatiallm_rgbb.atomic_io import atomic_directory
target = Path(sys.argv[1])
i = 0
print("ready", flush=True)
while True:
    i += 1
    with atomic_directory(target) as tmp:
        (tmp / "weights.bin").write_bytes(str(i).encode() * 50000)
        (tmp / "config.json").write_text(str(i))
"""


def _state(target: Path):
    recover_directory(target)
    cfg = (target / "config.json").read_text()
    weights = (target / "weights.bin").read_bytes()
    return cfg, weights


def test_sigkill_at_random_moments_leaves_a_complete_version(tmp_path):
    target = tmp_path / "adapter"
    target.mkdir()
    (target / "config.json").write_text("0")
    (target / "weights.bin").write_bytes(b"0" * 50000)
    for delay in (0.05, 0.11, 0.17, 0.23, 0.31, 0.4):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(target)], stdout=subprocess.PIPE)
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        cfg, weights = _state(target)
        assert weights == cfg.encode() * 50000, f"config {cfg} does not match its weights after a kill"
