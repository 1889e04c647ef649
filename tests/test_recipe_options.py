"""``spatiallm-rgbb train``'s parts that need no SpatialLM source: the yaml + ``rgbb:`` block, the torchrun
relaunch conditions, the DeepSpeed stage check, the missing-SpatialLM error (through the real CLI)."""

from __future__ import annotations

import json
import os
import sys

import pytest

from spatiallm_rgbb.cli import main
from spatiallm_rgbb.recipe import launch
from spatiallm_rgbb.recipe.options import load_recipe_args, parse_rgbb_block, valid_block_keys

SFT = """\
model_name_or_path: tiny_model
do_train: true
dataset: tiny_train
dataset_dir: data
template: spatiallm_qwen
learning_rate: 1.0e-5
output_dir: out
rgbb:
  alpha: 0.2
  semantic_source: labels
  box_margin: 0.05
"""


def _yaml(tmp_path, text=SFT, name="sft.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_block_is_taken_out_and_parsed(tmp_path):
    spl_args, options = load_recipe_args(_yaml(tmp_path))
    assert "rgbb" not in spl_args and spl_args["learning_rate"] == 1e-5 and spl_args["template"] == "spatiallm_qwen"
    assert options.enabled and options.semantic_source == "labels" and options.box_margin == 0.05
    assert options.config.alpha == 0.2


def test_overrides_reach_spatiallm_keys_and_the_block(tmp_path):
    pytest.importorskip("omegaconf")
    spl_args, options = load_recipe_args(_yaml(tmp_path), ["max_steps=4", "rgbb.alpha=0.3",
                                                          "rgbb.semantic_source=none", "learning_rate=2e-5"])
    assert spl_args["max_steps"] == 4 and spl_args["learning_rate"] == 2e-5
    assert options.config.alpha == 0.3 and options.semantic_source == "none"


def test_no_block_gives_defaults(tmp_path):
    spl_args, options = load_recipe_args(_yaml(tmp_path, "dataset: x\n"))
    assert spl_args == {"dataset": "x"} and options.semantic_source == "oracle" and options.enabled
    assert options.box_margin is None


@pytest.mark.parametrize("block, needle", [
    ({"alpah": 0.1}, "rgbb.alpah"),
    ({"semantic_source": "layout"}, "oracle, labels, none"),
    ({"box_margin": -1}, "box_margin"),
    ({"enabled": "yes"}, "rgbb.enabled"),
    ([1, 2], "mapping"),
    ({"alpha": "big"}, "alpha"),
])
def test_bad_block_is_named(block, needle):
    with pytest.raises(ValueError, match=needle):
        parse_rgbb_block(block, source="cfg.yaml")


def test_unknown_key_lists_the_valid_ones():
    with pytest.raises(ValueError) as err:
        parse_rgbb_block({"lr": 1e-3})
    text = str(err.value)
    assert "rgbb.lr" in text and all(k in text for k in ("alpha", "semantic_source", "box_margin", "enabled"))
    assert set(valid_block_keys()) >= {"alpha", "semantic_source", "box_margin", "enabled"}


@pytest.mark.parametrize("text, needle", [("[1, 2]\n", "mapping"), ("a: [\n", "not readable")])
def test_bad_yaml_named(tmp_path, text, needle):
    with pytest.raises(ValueError, match=needle):
        load_recipe_args(_yaml(tmp_path, text))


def test_bad_override_and_suffix(tmp_path):
    with pytest.raises(ValueError, match="key=value"):
        load_recipe_args(_yaml(tmp_path), ["max_steps"])
    with pytest.raises(ValueError, match=".yaml"):
        load_recipe_args(_yaml(tmp_path, "a: 1\n", name="cfg.txt"))
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_recipe_args(str(tmp_path / "missing.yaml"))


# ---------------------------------------------------------------------------------------------- relaunch
@pytest.mark.parametrize("env, devices, expected", [
    ({}, 0, False), ({}, 1, False), ({}, 2, True), ({"FORCE_TORCHRUN": "1"}, 0, True),
    ({"FORCE_TORCHRUN": "true"}, 0, True), ({"FORCE_TORCHRUN": "0"}, 4, True),
    ({"FORCE_TORCHRUN": "1", "LOCAL_RANK": "0"}, 0, False), ({"FORCE_TORCHRUN": "1", launch.RELAUNCHED_ENV: "1"}, 2, False),
])
def test_needs_torchrun_on_spatiallms_conditions(env, devices, expected):
    assert launch.needs_torchrun(env, devices) is expected


def test_torchrun_command_reads_spatiallms_variables():
    env = {"NNODES": "2", "NODE_RANK": "1", "NPROC_PER_NODE": "3", "MASTER_ADDR": "10.0.0.5", "MASTER_PORT": "29400",
           "STANDALONE": "1"}
    argv, out = launch.torchrun_command(["cfg.yaml", "max_steps=2"], env, devices=0, python="py")
    assert argv == ["py", "-m", "torch.distributed.run", "--standalone", "--nnodes", "2", "--node_rank", "1",
                    "--nproc_per_node", "3", "--master_addr", "10.0.0.5", "--master_port", "29400",
                    "-m", launch.WORKER_MODULE, "cfg.yaml", "max_steps=2"]
    assert out[launch.RELAUNCHED_ENV] == "1" and out["TORCH_NCCL_AVOID_RECORD_STREAMS"] == "1"


def test_torchrun_defaults():
    argv, _ = launch.torchrun_command(["c.yaml"], {}, devices=0, python="py")
    i = argv.index
    assert argv[i("--nnodes") + 1] == "1" and argv[i("--node_rank") + 1] == "0"
    assert argv[i("--nproc_per_node") + 1] == "1" and argv[i("--master_addr") + 1] == "127.0.0.1"
    assert 20001 <= int(argv[i("--master_port") + 1]) <= 29999 and "--standalone" not in argv
    argv, _ = launch.torchrun_command(["c.yaml"], {}, devices=4, python="py")
    assert argv[argv.index("--nproc_per_node") + 1] == "4"


@pytest.mark.parametrize("name, value", [("NPROC_PER_NODE", "two"), ("NNODES", "0"), ("MASTER_PORT", "http")])
def test_torchrun_bad_variables_named(name, value):
    with pytest.raises(ValueError, match=name):
        launch.torchrun_command(["c.yaml"], {name: value}, devices=0)


def test_source_on_pythonpath():
    env = launch.with_source_on_path({"PYTHONPATH": "/a"}, "/src")
    assert env["PYTHONPATH"].split(os.pathsep) == ["/src", "/a"] and env[launch.SRC_ENV] == "/src"


# ---------------------------------------------------------------------------------------------- deepspeed
def test_deepspeed_stages(tmp_path):
    for stage in (0, 1, 2):
        cfg = tmp_path / f"ds{stage}.json"
        cfg.write_text(json.dumps({"zero_optimization": {"stage": stage}}))
        assert launch.check_deepspeed({"deepspeed": str(cfg)}) == stage
    assert launch.check_deepspeed({}) is None
    cfg = tmp_path / "ds3.json"
    cfg.write_text(json.dumps({"zero_optimization": {"stage": 3}}))
    with pytest.raises(ValueError, match="ZeRO stage 3"):
        launch.check_deepspeed({"deepspeed": "ds3.json"}, base=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="no such DeepSpeed config"):
        launch.check_deepspeed({"deepspeed": "nope.json"}, base=str(tmp_path))


# ---------------------------------------------------------------------------------------------- missing SpatialLM
def _spatiallm_importable() -> bool:
    import importlib.util

    return importlib.util.find_spec("spatiallm") is not None


def test_missing_spatiallm_is_one_clear_error(tmp_path, capsys, monkeypatch):
    if _spatiallm_importable():
        pytest.skip("spatiallm is importable in this environment")
    monkeypatch.delenv(launch.SRC_ENV, raising=False)
    code = main(["train", _yaml(tmp_path, "do_train: true\n")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("spatiallm-rgbb train: error: SpatialLM is not importable")
    assert "--spatiallm_src" in err[0] and "omegaconf" in err[0]


def test_bad_spatiallm_src_is_named(tmp_path, capsys):
    code = main(["train", _yaml(tmp_path, "do_train: true\n"), "--spatiallm_src", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no spatiallm/tuner/trainer.py" in err[0]


def test_unknown_rgbb_key_through_the_cli(tmp_path, capsys):
    code = main(["train", _yaml(tmp_path, "rgbb:\n  alfa: 1\n")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "rgbb.alfa" in err[0] and err[0].startswith("spatiallm-rgbb train: error:")
