"""Bad input to ``spatiallm-rgbb infer``: every row exit code 2, one ``error:`` line naming the offending thing, no
traceback; a folder with a bad scene goes on and reports at the end; ``--skip_existing``; Ctrl-C; and a SIGKILL
during an output write leaves the old or the new layout, never part of one."""

from __future__ import annotations

import contextlib
import io
import os
import select
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import pytest
import torch

import spatiallm_rgbb.infer as infer
from spatiallm_rgbb.layout import Layout

from infer_files import infer_args, make_infer_files


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = make_infer_files(tmp_path_factory.mktemp("bad_infer"))["root"]
    bad = root / "bad"
    bad.mkdir()
    (bad / "garbage.ply").write_bytes(b"\x00\xffnot a ply at all" * 40)
    (bad / "truncated.ply").write_text("ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
                                       "property float z\nend_header\n0 0 0\n")
    (bad / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                                   "property float z\nend_header\n")
    (bad / "no_ply_here").mkdir()
    (bad / "a_file").write_text("x")
    np.save(bad / "labels_short.npy", np.zeros(5, dtype=np.int64))
    (bad / "labels_garbage.npy").write_bytes(b"not numpy")
    np.savez(bad / "masks_no_point_map.npz", furniture=np.zeros((1, 2, 2), dtype=bool))
    (bad / "masks_not_zip.npz").write_bytes(b"PK no zip")
    np.savez(bad / "masks_shape.npz", point_map=np.zeros((1, 4, 4, 3)), furniture=np.zeros((1, 2, 2), dtype=bool))
    np.save(bad / "target_2d.npy", np.zeros((3, 3), dtype=np.int64))
    np.save(bad / "target_range.npy", np.array([0, 10 ** 7]))
    np.savez(bad / "target_no_mask.npz", point_map=np.zeros((4, 4, 3)))
    (bad / "layout_latin1.txt").write_bytes("wall_0=Wall(0,0,0,1,0,0,2,0.1) # caf\xe9".encode("latin-1"))
    (bad / "label_map.json").write_text("{not json")
    # models: no config, garbage config, no weights, unregistered type
    for name in ("no_config", "garbage_config", "no_weights", "unknown_type"):
        (bad / name).mkdir()
    (bad / "garbage_config" / "config.json").write_text("{oops")
    (bad / "no_weights" / "config.json").write_text((root / "model" / "config.json").read_text())
    (bad / "unknown_type" / "config.json").write_text('{"model_type": "rgbb_never_registered"}')
    # adapters: empty folder, config without weights, truncated weights
    (bad / "adapter_empty").mkdir()
    (bad / "adapter_no_weights").mkdir()
    (bad / "adapter_no_weights" / "rgbb_config.json").write_text((root / "adapter" / "rgbb_config.json").read_text())
    (bad / "adapter_truncated").mkdir()
    (bad / "adapter_truncated" / "rgbb_config.json").write_text((root / "adapter" / "rgbb_config.json").read_text())
    data = (root / "adapter" / "rgbb_adapter.safetensors").read_bytes()
    (bad / "adapter_truncated" / "rgbb_adapter.safetensors").write_bytes(data[: len(data) // 2])
    return root


def run_cli(argv):
    """``spatiallm-rgbb infer *argv`` in-process through the console entry; (code, stderr)."""
    from spatiallm_rgbb.cli import main

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            code = main(["infer", *map(str, argv)])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:  # noqa: BLE001 - a row must fail on an escaping exception, not crash
            err.write(traceback.format_exc())
            code = 1
    return int(code or 0), err.getvalue()


def assert_error(argv, *names):
    code, err = run_cli(argv)
    assert "Traceback" not in err, err
    assert code == 2, f"exit {code}\n{err}"
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    for name in names:
        assert str(name) in lines[0], f"{name!r} not in {lines[0]!r}"
    return lines[0]


SCENE = "scenes/scene.ply"
ADAPTER = ("--adapter", "{root}/adapter")
# id: (point cloud, output, extra flags, model folder, names the error line must hold)
ROWS = {
    "missing_ply": ("nope.ply", "o.txt", (), "model", ("nope.ply",)),
    "folder_without_ply": ("bad/no_ply_here", "o", (), "model", ("no_ply_here", "no .ply")),
    "garbage_ply": ("bad/garbage.ply", "o.txt", (), "model", ("garbage.ply",)),
    "truncated_ply": ("bad/truncated.ply", "o.txt", (), "model", ("truncated.ply", "10")),
    "empty_ply": ("bad/empty.ply", "o.txt", (), "model", ("empty.ply",)),
    "model_missing": (SCENE, "o.txt", (), "bad/does_not_exist", ("does_not_exist",)),
    "model_no_config": (SCENE, "o.txt", (), "bad/no_config", ("config.json",)),
    # a local-looking -m that does not exist: one line at once, no Hub retries (issue 18)
    "model_local_path_missing": (SCENE, "o.txt", (), "bad/no_such_model",
                                 ("spatiallm-rgbb infer: error: -m/--model_path", "no_such_model", "no such folder")),
    "model_garbage_config": (SCENE, "o.txt", (), "bad/garbage_config", ("garbage_config",)),
    "model_no_weights": (SCENE, "o.txt", (), "bad/no_weights", ("no_weights",)),
    "model_unknown_type": (SCENE, "o.txt", (), "bad/unknown_type", ("rgbb_never_registered", "--host_module")),
    "host_module_missing": (SCENE, "o.txt", ("--host_module", "rgbb_no_such_module"), "model",
                            ("rgbb_no_such_module",)),
    "adapter_missing": (SCENE, "o.txt", ("--adapter", "{root}/bad/nope_adapter"), "model", ("nope_adapter",)),
    "adapter_empty": (SCENE, "o.txt", ("--adapter", "{root}/bad/adapter_empty"), "model",
                      ("adapter_empty", "rgbb_config.json")),
    "adapter_no_weights": (SCENE, "o.txt", ("--adapter", "{root}/bad/adapter_no_weights"), "model",
                           ("rgbb_adapter.safetensors",)),
    "adapter_truncated": (SCENE, "o.txt", ("--adapter", "{root}/bad/adapter_truncated"), "model",
                          ("adapter_truncated",)),
    "unknown_category": (SCENE, "o.txt", ("-c", "sofa", "spaceship"), "model", ("spaceship", "dining_chair")),
    "bad_detect_type": (SCENE, "o.txt", ("-d", "walls"), "model", ("walls",)),
    "bad_device": (SCENE, "o.txt", ("--device", "gpu0"), "model", ("gpu0",)),
    "bad_dtype": (SCENE, "o.txt", ("--inference_dtype", "int8"), "model", ("int8",)),
    "output_under_a_file": (SCENE, "bad/a_file/o.txt", (), "model", ("a_file",)),
    "folder_input_file_output": ("scenes", "o.txt", (), "model", ("o.txt", "output folder")),
    "labels_wrong_length": (SCENE, "o.txt", (*ADAPTER, "--labels", "{root}/bad/labels_short.npy"), "model",
                            ("labels_short.npy", "5")),
    "labels_missing": (SCENE, "o.txt", (*ADAPTER, "--labels", "{root}/bad/nope.npy"), "model", ("nope.npy",)),
    "labels_garbage": (SCENE, "o.txt", (*ADAPTER, "--labels", "{root}/bad/labels_garbage.npy"), "model",
                       ("labels_garbage.npy",)),
    "label_map_garbage": (SCENE, "o.txt", (*ADAPTER, "--labels", "{root}/labels/scene.npy", "--label_map",
                                           "{root}/bad/label_map.json"), "model", ("label_map.json",)),
    "masks_without_point_map": (SCENE, "o.txt", (*ADAPTER, "--masks", "{root}/bad/masks_no_point_map.npz"), "model",
                                ("masks_no_point_map.npz", "point_map")),
    "masks_not_an_archive": (SCENE, "o.txt", (*ADAPTER, "--masks", "{root}/bad/masks_not_zip.npz"), "model",
                             ("masks_not_zip.npz",)),
    "masks_shape_mismatch": (SCENE, "o.txt", (*ADAPTER, "--masks", "{root}/bad/masks_shape.npz"), "model",
                             ("masks_shape.npz", "furniture")),
    "target_2d": (SCENE, "o.txt", (*ADAPTER, "--target", "{root}/bad/target_2d.npy"), "model", ("target_2d.npy",)),
    "target_out_of_range": (SCENE, "o.txt", (*ADAPTER, "--target", "{root}/bad/target_range.npy"), "model",
                            ("target_range.npy",)),
    "target_npz_without_mask": (SCENE, "o.txt", (*ADAPTER, "--target", "{root}/bad/target_no_mask.npz"), "model",
                                ("target_no_mask.npz", "mask")),
    "layout_missing": (SCENE, "o.txt", (*ADAPTER, "--layout", "{root}/bad/nope_layout.txt"), "model",
                       ("nope_layout.txt",)),
    "layout_not_utf8": (SCENE, "o.txt", (*ADAPTER, "--layout", "{root}/bad/layout_latin1.txt"), "model",
                        ("layout_latin1.txt", "UTF-8")),
    "layout_is_a_ply": (SCENE, "o.txt", (*ADAPTER, "--layout", "{root}/" + SCENE), "model",
                        ("--layout", "PLY point cloud")),
    "box_margin_negative": (SCENE, "o.txt", (*ADAPTER, "--layout", "{root}/layout.txt", "--box_margin", "-0.1"),
                            "model", ("box_margin",)),
    "two_sources": (SCENE, "o.txt", (*ADAPTER, "--layout", "{root}/layout.txt", "--labels", "{root}/labels/scene.npy"),
                    "model", ("at most one",)),
    "source_without_adapter": (SCENE, "o.txt", ("--layout", "{root}/layout.txt"), "model", ("--adapter",)),
    "label_map_without_labels": (SCENE, "o.txt", ("--label_map", "groups"), "model", ("--label_map",)),
    "intensity_zero": (SCENE, "o.txt", ("--intensity", "0"), "model", ("--intensity",)),
    "max_new_tokens_zero": (SCENE, "o.txt", ("--max_new_tokens", "0"), "model", ("--max_new_tokens",)),
    "bad_precedence": (SCENE, "o.txt", ("--precedence", "opening,sofa"), "model", ("sofa",)),
    "missing_code_template": (SCENE, "o.txt", ("-t", "{root}/bad/nope_template.txt"), "model", ("nope_template.txt",)),
}


@pytest.mark.parametrize("case", [pytest.param(v, id=k) for k, v in ROWS.items()])
def test_bad_input_row(files, tmp_path, case):
    cloud, output, extra, model, names = case
    root = files
    extra = [e.format(root=root) for e in extra]
    out = root / output if output.startswith("bad/") else tmp_path / output
    argv = ["-p", root / cloud, "-o", out, *infer_args(root / model), *extra]
    assert_error(argv, *names)
    assert not (tmp_path / "o.txt").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_device_cuda_without_cuda(files, tmp_path):
    argv = ["-p", files / SCENE, "-o", tmp_path / "o.txt", *infer_args(files / "model")]
    argv[argv.index("cpu")] = "cuda"
    assert_error(argv, "--device cuda", "CUDA is not available")


def test_a_bad_scene_in_a_folder_does_not_stop_the_others(files, tmp_path):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for name in ("a", "c"):
        (scenes / f"{name}.ply").write_bytes((files / SCENE).read_bytes())
    (scenes / "b.ply").write_bytes((files / "bad" / "garbage.ply").read_bytes())
    (scenes / "d.ply").write_bytes((files / "bad" / "truncated.ply").read_bytes())
    code, err = run_cli(["-p", scenes, "-o", tmp_path / "out", *infer_args(files / "model")])
    assert code == 2 and "Traceback" not in err, err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.txt", "c.txt"]
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 3 and "b.ply" in errors[0] and "d.ply" in errors[1], errors
    assert "2 of 4 scenes failed" in errors[2]
    # the failures are reported after the last scene's summary
    assert err.rindex("c.ply ->") < err.index(errors[0])


def test_skip_existing_continues_where_a_run_stopped(files, tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "scene.txt").write_text("KEEP")
    seen = []
    real = infer.scene.predict_layout

    def counting(model, tok, points, *args, where="", **kwargs):
        seen.append(Path(where).name)
        return real(model, tok, points, *args, where=where, **kwargs)

    monkeypatch.setattr(infer.scene, "predict_layout", counting)
    code, err = run_cli(["-p", files / "scenes", "-o", out, "--skip_existing", *infer_args(files / "model")])
    assert code == 0, err
    assert seen == ["other.ply"] and (out / "scene.txt").read_text() == "KEEP" and "1 of 2 layouts exist" in err
    monkeypatch.setattr(infer.loading, "load_model", lambda *a, **k: pytest.fail("nothing left to do: no load"))
    code, err = run_cli(["-p", files / "scenes", "-o", out, "--skip_existing", *infer_args(files / "model")])
    assert code == 0 and "2 of 2 layouts exist" in err


# Each writer is a fresh interpreter (no fork: forking a process that has loaded torch can deadlock): it loads the
# model once, then reruns `infer` on one scene over the same output in a loop, the generated text a layout of N
# identical walls whose position changes every run, fsync slowed down so that kills land inside the output write
# (temporary file written, not yet renamed over the old one). It prints "ready" after its first complete run. The
# test SIGKILLs each writer after a delay and keeps a copy of the output as the kill left it; the last writer gets
# SIGINT (Ctrl-C) instead.
_WRITER = r"""
import faulthandler, itertools, os, signal, sys, time
# a process started in the background by a non-interactive shell inherits SIGINT ignored, and Python then leaves it
# ignored: the Ctrl-C below would be lost (the writer loops on); restore Python's default handler
signal.signal(signal.SIGINT, signal.default_int_handler)
faulthandler.register(signal.SIGUSR1)  # the test asks for every thread's stack if the writer does not exit
import spatiallm_rgbb.infer as infer
cloud, out, model_dir, n, first = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
loaded = infer.loading.load_model(model_dir, dtype="float32", device="cpu")
infer.loading.load_model = lambda *a, **k: loaded
runs = itertools.count(first)
def text(model, tok, rows, **kw):
    i = next(runs)
    return "\n".join(f"wall_{k}=Wall({i},{i},0,{i + 40},{i},0,100,8)" for k in range(n))
infer.scene.generate_layout_text = text
real_fsync = os.fsync
def slow_fsync(fd):
    time.sleep(0.03)
    real_fsync(fd)
os.fsync = slow_fsync
argv = ["-p", cloud, "-o", out, "-m", model_dir, "--device", "cpu", "--inference_dtype", "float32", "--no_cleanup"]
rc = infer.main(argv)
print("ready", flush=True)
while rc == 0:
    rc = infer.main(argv)
sys.exit(rc)
"""


def _start_writer(files: Path, out: Path, n: int, first: int) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false")
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(files / SCENE), str(out), str(files / "model"), str(n),
                             str(first)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    ready, _, _ = select.select([proc.stdout], [], [], 300)
    line = proc.stdout.readline() if ready else ""
    if line.strip() != "ready":
        proc.kill()
        _, err = proc.communicate(timeout=60)
        pytest.fail(f"writer did not complete a first run: {line!r}\n{err[-3000:]}")
    return proc


def _complete_layout(path: Path, n: int) -> bool:
    layout = Layout.from_text(path.read_text(), warn=False)
    positions = {(w.ax, w.ay) for w in layout.walls}
    return len(layout.walls) == n and not layout.warnings and len(positions) == 1


@pytest.mark.slow
def test_sigkill_during_output_writes_leaves_a_complete_layout_and_ctrl_c_no_traceback(files, tmp_path):
    n, delays = 300, (0.0, 0.017, 0.041)
    out = tmp_path / "scene.txt"
    for k, delay in enumerate(delays):
        proc = _start_writer(files, out, n, first=1 + 100_000 * k)
        time.sleep(delay)
        proc.kill()
        proc.communicate(timeout=60)
        assert _complete_layout(out, n), f"kill {k} (after {delay} s) left an incomplete layout"
    proc = _start_writer(files, out, n, first=1 + 100_000 * len(delays))
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)  # faulthandler: where it is stuck
        time.sleep(2)
        proc.kill()
        _, err = proc.communicate(timeout=60)
        pytest.fail(f"the interrupted writer did not exit within 120 s; its stacks:\n{err[-6000:]}")
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted" in err and "--skip_existing" in err and "Traceback" not in err, err[-3000:]
    assert _complete_layout(out, n)


@pytest.mark.slow  # a fresh interpreter
def test_missing_local_model_path_fails_before_torch_is_imported(files, tmp_path):
    """``-m ./no/such/folder``: one error line within seconds (no torch / transformers import, no Hub retries)."""
    code = ("import sys; from spatiallm_rgbb.cli import main; rc = main(sys.argv[1:]); "
            "print('torch' in sys.modules, file=sys.stderr); sys.exit(rc)")
    proc = subprocess.run([sys.executable, "-c", code, "infer", "-p", str(files / SCENE), "-o", str(tmp_path / "o.txt"),
                           "-m", "./no/such/model"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[0] == ("spatiallm-rgbb infer: error: -m/--model_path ./no/such/model: no such folder (a local path; "
                        "a Hub id looks like 'org/name')")
    assert lines[1] == "False"  # torch was never imported
