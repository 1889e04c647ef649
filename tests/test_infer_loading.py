"""Loading the user's host: folder or Hub id, model types registered by their package, device / dtype / template.

The stand-in point-LLM (:mod:`standin_host`) registers its own ``model_type`` when imported, as SpatialLM does; its
saved folder is written without importing it, and the "not registered" checks run in a fresh interpreter.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

import spatiallm_rgbb.infer as infer
from spatiallm_rgbb.layout import Layout
from spatiallm_rgbb.models import registration
from spatiallm_rgbb.models.registration import HostRegistrationError

from infer_files import STANDIN_TYPE, fake_hub_cache, infer_args, make_infer_files

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return make_infer_files(tmp_path_factory.mktemp("infer_loading"))


_FRESH = r"""
import contextlib, io, json, os, sys
from spatiallm_rgbb.infer import main

def run(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(argv)
    return {"code": code, "stderr": err.getvalue(), "standin_imported": "standin_host" in sys.modules}

root, hub_id = sys.argv[1], sys.argv[2]
fast = ["--greedy", "--max_new_tokens", "8", "--device", "cpu", "--inference_dtype", "float32"]
cloud = os.path.join(root, "scenes", "scene.ply")
out = {
    "no_flag": run(["-p", cloud, "-o", os.path.join(root, "fresh", "a.txt"), "-m", os.path.join(root, "standin"), *fast]),
    "hub_no_flag": run(["-p", cloud, "-o", os.path.join(root, "fresh", "b.txt"), "-m", hub_id, *fast]),
    "hub_flag": run(["-p", cloud, "-o", os.path.join(root, "fresh", "c.txt"), "-m", hub_id,
                     "--host_module", "standin_host", *fast]),
    "missing_hub_id": run(["-p", cloud, "-o", os.path.join(root, "fresh", "d.txt"), "-m", "rgbb-test/not-cached", *fast]),
}
print(json.dumps(out))
"""


def test_unregistered_type_gets_one_clear_error_and_a_cached_hub_id_loads_with_host_module(files, tmp_path):
    """Fresh interpreter (the stand-in never imported), offline, a fake HF cache: the Hub-id path end to end."""
    root = files["root"]
    fake_hub_cache(tmp_path / "hub", "rgbb-test/standin", root / "standin")
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HUB_CACHE=str(tmp_path / "hub"), HF_HOME=str(tmp_path / "hf"),
               PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]), OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", _FRESH, str(root), "rgbb-test/standin"], capture_output=True,
                          text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("no_flag", "hub_no_flag"):
        res = got[key]
        errors = [line for line in res["stderr"].splitlines() if "error:" in line]
        assert res["code"] == 2 and len(errors) == 1 and not res["standin_imported"], res
        assert STANDIN_TYPE in errors[0] and "--host_module" in errors[0], errors[0]
        assert "upgrade" not in res["stderr"].lower() and "Traceback" not in res["stderr"]
    assert got["hub_flag"]["code"] == 0 and got["hub_flag"]["standin_imported"], got["hub_flag"]
    # the Hub id loaded the stand-in's weights (those of model/): the same greedy layout as the folder in-process
    same = tmp_path / "same.txt"
    fast = ["--greedy", "--max_new_tokens", "8", "--device", "cpu", "--inference_dtype", "float32"]
    assert infer.main(["-p", str(root / "scenes" / "scene.ply"), "-o", str(same), "-m", str(root / "model"), *fast]) == 0
    assert (root / "fresh" / "c.txt").read_text() == same.read_text()
    Layout.from_text(same.read_text(), warn=False)
    missing = got["missing_hub_id"]
    assert missing["code"] == 2 and "rgbb-test/not-cached" in missing["stderr"] and "Traceback" not in missing["stderr"]
    assert not (root / "fresh" / "a.txt").exists() and not (root / "fresh" / "d.txt").exists()


def test_load_model_with_host_module_builds_the_registered_class(files):
    model, tok = infer.load_model(files["root"] / "standin", dtype="float32", device="cpu", host_module="standin_host")
    import standin_host

    assert type(model) is standin_host.StandinForCausalLM and model.config.model_type == STANDIN_TYPE
    assert not model.training and tok is not None
    assert next(model.point_backbone.parameters()).dtype == torch.float32


def test_host_module_that_does_not_import_names_type_package_and_flag(files):
    with pytest.raises(HostRegistrationError) as info:
        infer.load_model(files["root"] / "model", dtype="float32", device="cpu", host_module="rgbb_no_such_package")
    msg = str(info.value)
    assert "rgbb_no_such_package" in msg and "--host_module" in msg and "spatiallm_rgbb_reference" in msg


def test_a_known_type_imports_its_package_and_says_which_to_install(files, tmp_path, monkeypatch):
    folder = tmp_path / "known"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"model_type": "rgbb_known_type"}))
    monkeypatch.setitem(registration.KNOWN_HOST_PACKAGES, "rgbb_known_type", "rgbb_missing_pkg")
    with pytest.raises(HostRegistrationError) as info:
        registration.ensure_host_registered(folder)
    msg = str(info.value)
    assert "'rgbb_known_type'" in msg and "'rgbb_missing_pkg'" in msg and "--host_module" in msg
    assert "upgrade" not in msg.lower()


@pytest.mark.skipif(registration.is_registered("spatiallm_qwen"), reason="SpatialLM is installed here")
def test_spatiallm_types_point_to_the_spatiallm_package(tmp_path):
    import importlib.util

    if importlib.util.find_spec("spatiallm") is not None:
        pytest.skip("the spatiallm package is importable here")
    for model_type in ("spatiallm_qwen", "spatiallm_llama"):
        folder = tmp_path / model_type
        folder.mkdir()
        (folder / "config.json").write_text(json.dumps({"model_type": model_type}))
        with pytest.raises(HostRegistrationError, match=r"'spatiallm'.*SpatialLM.*--host_module"):
            registration.ensure_host_registered(folder)


def test_config_without_model_type_and_missing_folder(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="model_type"):
        registration.read_model_type(tmp_path)
    with pytest.raises(FileNotFoundError, match="config.json"):
        registration.read_model_type(_empty(tmp_path))


def _empty(tmp_path: Path) -> Path:
    folder = tmp_path / "empty"
    folder.mkdir(exist_ok=True)
    return folder


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_without_cuda_is_a_clear_error():
    for device in ("cuda", "cuda:1"):
        with pytest.raises(ValueError, match="CUDA is not available.*--device cpu"):
            infer.resolve_device(device)
    with pytest.raises(ValueError, match="expected cpu, cuda"):
        infer.resolve_device("gpu0")


def test_auto_dtype_is_float32_on_cpu_with_a_note(capsys):
    assert infer.resolve_dtype("auto", torch.device("cpu")) == torch.float32
    assert "float32 on CPU" in capsys.readouterr().err
    assert infer.resolve_dtype("auto", torch.device("cuda"), note=False) == torch.bfloat16
    assert infer.resolve_dtype("bfloat16", torch.device("cpu")) == torch.bfloat16
    with pytest.raises(ValueError, match="inference_dtype 'int8'"):
        infer.resolve_dtype("int8", torch.device("cpu"))


def test_code_template_default_falls_back_to_the_model_folder(files, tmp_path, monkeypatch, capsys):
    """SpatialLM's default ``code_template.txt`` in the working folder wins; else the model folder's is used."""
    root = files["root"]
    model = tmp_path / "model_with_template"
    import shutil

    shutil.copytree(root / "model", model)
    (model / "code_template.txt").write_text("MODEL_TEMPLATE")
    seen = []

    def fake_generate(model_, tok, point_cloud, **kwargs):
        seen.append(kwargs["code_template"])
        return ""

    monkeypatch.setattr(infer.scene, "generate_layout_text", fake_generate)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    cloud = str(root / "scenes" / "scene.ply")
    assert infer.main(["-p", cloud, "-o", str(tmp_path / "a.txt"), *infer_args(model)]) == 0
    (work / "code_template.txt").write_text("CWD_TEMPLATE")
    assert infer.main(["-p", cloud, "-o", str(tmp_path / "b.txt"), *infer_args(model)]) == 0
    assert seen == ["MODEL_TEMPLATE", "CWD_TEMPLATE"]
    rc = infer.main(["-p", cloud, "-o", str(tmp_path / "c.txt"), "-t", "nope.txt", *infer_args(model)])
    assert rc == 2 and "nope.txt" in capsys.readouterr().err


@pytest.mark.parametrize("path,local", [
    ("manycore-research/SpatialLM1.1-Qwen-0.5B", False), ("gpt2", False), ("org/name.v2", False),
    ("./model", True), ("../model", True), ("/data/model", True), ("~/model", True), ("a/b/c", True),
    ("out/", True), ("org/../name", True), ("C:\\models\\m", True),
])
def test_a_local_looking_model_path_is_told_from_a_hub_id(path, local):
    from spatiallm_rgbb.hub_ids import looks_local

    assert looks_local(path) is local


def test_a_missing_local_model_path_fails_at_once_naming_the_flag(tmp_path):
    import time

    from spatiallm_rgbb.infer.loading import load_model

    t0 = time.perf_counter()
    with pytest.raises(FileNotFoundError, match="-m/--model_path .*nope.*no such folder"):
        load_model(tmp_path / "nope")
    assert time.perf_counter() - t0 < 5  # no Hub retries
