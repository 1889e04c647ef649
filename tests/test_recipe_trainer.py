"""The trainer subclass ``spatiallm-rgbb train`` puts in place of SpatialLM's ``CustomSeq2SeqTrainer``, here on
its base class ``transformers.Seq2SeqTrainer`` (real Trainer, the project's reference host; no SpatialLM needed):
RGBB terms logged, the adapter and the complete marker in every checkpoint, the adapter beside the final model,
the plugin's parameters in their own optimizer group at the config's ``plugin_lr``."""

from __future__ import annotations

import json

import pytest
import torch
from transformers import Seq2SeqTrainer, Seq2SeqTrainingArguments

from spatiallm_rgbb import wrap
from spatiallm_rgbb.data import LayoutDataset, PointCloudCollator, SceneRecord
from spatiallm_rgbb.data.tiny_scene import tiny_room
from spatiallm_rgbb.models.reference import build_reference_host
from spatiallm_rgbb.recipe.outputs import COMPLETE_MARKER
from spatiallm_rgbb.recipe.session import rgbb_trainer_class


@pytest.mark.slow
def test_trainer_subclass_saves_adapters_marks_checkpoints_and_logs(tmp_path, tokenizer):
    room = tiny_room(step=0.2)
    host, _ = build_reference_host(tokenizer=tokenizer, seed=0)
    wrap(host)
    host.train()
    data = LayoutDataset([SceneRecord("r", points=room.points, colors=room.colors, layout=room.layout_text)],
                         tokenizer, augment=True)
    args = Seq2SeqTrainingArguments(str(tmp_path / "out"), max_steps=2, save_steps=1, logging_steps=1,
                                    per_device_train_batch_size=1, remove_unused_columns=False, report_to=[],
                                    learning_rate=1e-3, use_cpu=True)
    cls = rgbb_trainer_class(Seq2SeqTrainer)
    trainer = cls(model=host, args=args, train_dataset=data, data_collator=PointCloudCollator(tokenizer.pad_token_id))
    trainer.train()
    trainer.save_model()
    out = tmp_path / "out"
    for step in (1, 2):
        assert (out / f"checkpoint-{step}" / "rgbb_adapter" / "rgbb_config.json").is_file()
        assert json.loads((out / f"checkpoint-{step}" / COMPLETE_MARKER).read_text())["global_step"] == step
    assert (out / "rgbb_adapter" / "rgbb_adapter.safetensors").is_file()
    rows = [h for h in trainer.state.log_history if "loss" in h]
    assert rows and all("loss_ar" in h and "loss_ratio" in h for h in rows)
    plugin_ids = {id(p) for p in host.rgbb.parameters()}
    groups = [{id(p) for p in g["params"]} for g in trainer.optimizer.param_groups]
    covered = set().union(*groups)
    assert plugin_ids <= covered  # every plugin parameter is optimised
    plugin_groups = [g for g, ids in zip(trainer.optimizer.param_groups, groups) if ids and ids <= plugin_ids]
    assert plugin_groups and {g["initial_lr"] for g in plugin_groups} == {host.rgbb.config.plugin_lr}


def test_wrap_leaves_the_runs_random_stream_alone(tokenizer):
    """The plugin's initialisation draws from a side stream: the global stream after wrapping is the plain run's,
    and the same seed builds the same plugin (every rank alike)."""
    from spatiallm_rgbb.recipe.session import _wrap_off_the_stream

    hosts = [build_reference_host(tokenizer=tokenizer, seed=0)[0] for _ in range(2)]
    torch.manual_seed(42)
    _wrap_off_the_stream(hosts[0], None)
    after_wrap = torch.rand(4)
    torch.manual_seed(42)
    plain = torch.rand(4)
    torch.manual_seed(42)
    _wrap_off_the_stream(hosts[1], None)
    assert torch.equal(after_wrap, plain)
    for a, b in zip(hosts[0].rgbb.state_dict().values(), hosts[1].rgbb.state_dict().values()):
        assert torch.equal(a, b)
