"""``spatiallm-rgbb train`` on SpatialLM's REAL tuner (its source from SPATIALLM_SRC; skipped without it).

A tiny random-weight SpatialLM folder (SpatialLM's own SpatialLMQwenForCausalLM + Sonata), a dataset written by
SpatialLM's own create_dataset, SpatialLM's shipped configs/spatiallm_sft.yaml with CPU-sized overrides, and the
installed console script, as a user runs it:

- one process: RGBB terms in trainer_state.json and SpatialLM's tensorboard reporter, the adapter + complete marker in every checkpoint, the adapter in
  output_dir, and load_trained(output_dir) giving the logits of the trained state (the Trainer's saved tensors);
- two gloo ranks (FORCE_TORCHRUN=1 NPROC_PER_NODE=2): world size 2, checkpoints with the adapter;
- resume after SIGKILL: a half-written last checkpoint is set aside and the run resumes from the last complete one;
- the code in SpatialLM's mm_plugin (in-process): 12-column rows whose code names the geometry after SpatialLM's
  random rotation / scale / grid sampling (the oracle on the augmented target layout agrees).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import recipe_real as rr

pytestmark = [pytest.mark.slow, pytest.mark.skipif(rr.missing_reason() is not None,
                                                   reason=str(rr.missing_reason()))]
CLI = [sys.executable, "-m", "spatiallm_rgbb", "train"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("recipe_real")
    layouts = rr.build_dataset(root / "data", n=3)
    rr.build_model_folder(root / "model", layouts)
    return root


def _train(world, name, rgbb=None, extra_env=None, timeout=900, **overrides):
    cfg = rr.write_sft_yaml(world / f"{name}.yaml", world / "model", world / "data", world / name, rgbb=rgbb,
                            **overrides)
    proc = subprocess.run(CLI + [str(cfg), "--compat"], env=rr.subprocess_env(extra_env), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=timeout, cwd=str(world))
    assert proc.returncode == 0, proc.stdout[-4000:]
    return world / name, proc.stdout


def _check_checkpoints(out: Path, steps):
    for step in steps:
        ckpt = out / f"checkpoint-{step}"
        assert (ckpt / "rgbb_adapter" / "rgbb_config.json").is_file(), sorted(os.listdir(ckpt))
        assert json.loads((ckpt / "rgbb_checkpoint.json").read_text())["global_step"] == step


def test_one_process_trains_logs_saves_and_reloads(world):
    import torch
    from safetensors.torch import load_file
    from transformers import AutoModelForCausalLM

    from spatiallm_rgbb import wrap
    from spatiallm_rgbb.adapter_io import read_adapter
    from spatiallm_rgbb.recipe import load_trained

    out, log = _train(world, "one", report_to="tensorboard", logging_dir=str(world / "one_tb"))
    assert "checked 3 record(s) of tiny_train" in log and "world size: 1" in log
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(next((world / "one_tb").rglob("events.out.tfevents.*")).parent)).Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/loss", "train/loss_ar", "train/loss_ratio", "train/routing_wall"} <= tags, sorted(tags)
    _check_checkpoints(out, (2, 4))
    assert (out / "rgbb_adapter" / "rgbb_adapter.safetensors").is_file()
    history = json.loads((out / "trainer_state.json").read_text())["log_history"]
    rows = [h for h in history if "loss" in h]
    assert len(rows) == 4 and all({"loss_ar", "loss_ratio", "loss_budget", "entropy"} <= set(h) for h in rows)
    assert all(abs(h["loss_total"] - h["loss"]) < 1e-3 for h in rows)

    sys.path[:0] = [p for p in rr.env_paths() if p not in sys.path]
    from spatiallm_rgbb import compat

    with compat.enabled("cpu"):
        model, tok = load_trained(out, dtype="float32", device="cpu")
        again, _ = load_trained(out / "checkpoint-4", dtype="float32", device="cpu")
        # the trained model exactly: every tensor the Trainer saved (rgbb.* included) into a wrapped host
        ref = AutoModelForCausalLM.from_pretrained(out, torch_dtype=torch.float32)
        wrap(ref, read_adapter(out / "rgbb_adapter").config)
        ref.load_state_dict(load_file(str(out / "model.safetensors")), strict=True)
        ref.eval()
        base = AutoModelForCausalLM.from_pretrained(world / "model", torch_dtype=torch.float32)
        wrap(base, read_adapter(out / "rgbb_adapter").config)
        base.eval()
        rows12 = _scene_rows(world)
        ids = torch.tensor([[tok.convert_tokens_to_ids("<|point_start|>"), tok.convert_tokens_to_ids("<|point_pad|>"),
                             tok.convert_tokens_to_ids("<|point_end|>")] + tok("wall_0=Wall(")["input_ids"]])
        got, got2, want, untrained = (_logits(m, ids, rows12) for m in (model, again, ref, base))
    assert torch.isfinite(want).all()
    assert torch.allclose(got, want, atol=1e-5, rtol=0), float((got - want).abs().max())
    assert torch.allclose(got2, want, atol=1e-5, rtol=0), float((got2 - want).abs().max())
    assert not torch.allclose(want, untrained, atol=1e-4), "training changed nothing?"


def _scene_rows(world):
    import torch

    from spatiallm_rgbb.data.ply import read_point_cloud
    from spatiallm_rgbb.data.preprocess import preprocess_point_cloud
    from spatiallm_rgbb.recipe.scene_codes import oracle_groups_from_text

    sid = sorted((world / "data" / "pcd").glob("*.ply"))[0]
    cloud = read_point_cloud(sid)
    groups = oracle_groups_from_text(cloud.points, (world / "data" / "layout" / f"{sid.stem}.txt").read_text(), str(sid))
    pre = preprocess_point_cloud(cloud.points, cloud.colors, groups=groups)
    return torch.as_tensor(pre.point_cloud)[None]


def _logits(model, ids, rows):
    import torch

    torch.manual_seed(0)
    with torch.no_grad():
        return model(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=rows).logits.float()


def test_code_names_the_geometry_after_spatiallms_augmentation(world):
    """In SpatialLM's own mm_plugin (random rotation on, train-mode GridSample): 12-column rows, and the code of
    each kept voxel agrees with the oracle run on the AUGMENTED target layout SpatialLM wrote for the same sample."""
    sys.path[:0] = [p for p in rr.env_paths() if p not in sys.path]
    from spatiallm_rgbb.codes import codes_to_groups
    from spatiallm_rgbb.data.oracle import oracle_from_text
    from spatiallm_rgbb.recipe.launch import import_tuner
    from spatiallm_rgbb.recipe.options import RecipeOptions
    from spatiallm_rgbb.recipe.session import RecipeSession

    tuner = import_tuner(rr.SRC)
    template = __import__("spatiallm.tuner.data.template", fromlist=["x"])
    original = tuner.mm_plugin.SpatialLMPlugin
    record = json.loads((world / "data" / "tiny_train.json").read_text())[0]
    path = str(world / "data" / record["point_clouds"][0])
    messages = [{"role": "user", "content": record["conversations"][0]["value"]},
                {"role": "assistant", "content": record["conversations"][1]["value"]}]
    agreements, angles = [], set()
    with RecipeSession(tuner, RecipeOptions(semantic_source="oracle")):
        template.register_spatiallm_templates(cutoff_len=4096, num_bins=1280, random_rotation=True)
        for name in ("spatiallm_qwen", "spatiallm_llama"):  # both of SpatialLM's templates get the code columns
            plugin = template.TEMPLATES[name].mm_plugin
            assert type(plugin).__name__ == "RGBBSpatialLMPlugin" and isinstance(plugin, original), name
        for seed in range(3):
            np.random.seed(seed)
            out = plugin.get_mm_inputs([path], [messages])
            rows = out["point_clouds"][0].numpy()
            rows = rows[~np.isnan(rows).any(axis=1)]
            assert rows.shape[1] == 12
            target = out["messages"][0][1]["content"]
            after = oracle_from_text(rows[:, 3:6].astype(np.float64), target, discretized_num_bins=1280).groups
            code = codes_to_groups(rows[:, 9:12])
            assert len(set(code.tolist())) >= 3, "the code should name furniture, wall and opening points"
            agreements.append(float((after == code).mean()))
            angles.add(round(float(rows[:, 3].max() - rows[:, 3].min()), 3))  # the extent changes with the draw
    assert tuner.mm_plugin.SpatialLMPlugin is original  # the session restored SpatialLM's class
    assert min(agreements) > 0.9, agreements
    assert len(angles) > 1


def _free_port() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def test_two_gloo_ranks(world):
    out, log = _train(world, "ddp", extra_env={"FORCE_TORCHRUN": "1", "NPROC_PER_NODE": "2",
                                               "MASTER_PORT": _free_port()})
    assert "relaunching under torchrun" in log and "world size: 2" in log
    _check_checkpoints(out, (2, 4))
    assert (out / "rgbb_adapter" / "rgbb_config.json").is_file()
    history = json.loads((out / "trainer_state.json").read_text())["log_history"]
    assert all("loss_ar" in h for h in history if "loss" in h)


def test_resume_after_sigkill_skips_a_half_written_checkpoint(world):
    cfg = rr.write_sft_yaml(world / "resume.yaml", world / "model", world / "data", world / "resume", max_steps=6)
    out = world / "resume"
    with open(world / "resume_first.log", "w") as log:
        proc = subprocess.Popen(CLI + [str(cfg), "--compat"], env=rr.subprocess_env(), stderr=log, stdout=log,
                                cwd=str(world))
        deadline = time.time() + 900
        while not (out / "checkpoint-2" / "rgbb_checkpoint.json").is_file():
            assert proc.poll() is None and time.time() < deadline, (world / "resume_first.log").read_text()[-3000:]
            time.sleep(0.5)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    half = out / "checkpoint-4"  # what a kill in the middle of the next save leaves: no marker, truncated weights
    if not (half / "rgbb_checkpoint.json").is_file():
        half.mkdir(exist_ok=True)
        weights = (out / "checkpoint-2" / "model.safetensors").read_bytes()
        (half / "model.safetensors").write_bytes(weights[: len(weights) // 3])
    proc = subprocess.run(CLI + [str(cfg), "--compat"], env=rr.subprocess_env(), stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=900, cwd=str(world))
    log = proc.stdout
    assert proc.returncode == 0, log[-4000:]
    assert "checkpoint-4 was not completely written" in log
    assert f"Resuming training from {out / 'checkpoint-2'}" in log
    assert (out / "checkpoint-4.incomplete").is_dir()
    _check_checkpoints(out, (4, 6))
    state = json.loads((out / "trainer_state.json").read_text())
    assert state["global_step"] == 6
    assert "rgbb." not in "".join(line for line in log.splitlines() if "not used" in line or "missing" in line.lower())
