"""The SpatialLM-style Dataset and the NaN-padding collator, through one real Trainer step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import spatiallm_rgbb as rgbb
from spatiallm_rgbb.data import LayoutDataset, PointCloudCollator, SceneRecord
from spatiallm_rgbb.data.tiny_scene import tiny_room
from spatiallm_rgbb.layout import Layout
from spatiallm_rgbb.models.tokenizer import POINT_END, POINT_START


@pytest.fixture(scope="module")
def room():
    return tiny_room(step=0.1)


def _records(room, n=2):
    return [
        SceneRecord(f"room{i}", points=room.points + i * 0.5, colors=room.colors, layout=room.layout_text)
        for i in range(n)
    ]


def test_sample_has_the_spatiallm_prompt_masked_labels_and_the_discretized_layout(room, tokenizer):
    ds = LayoutDataset(_records(room, 1), tokenizer, code_source="oracle")
    sample = ds[0]
    ids, labels = sample["input_ids"], sample["labels"]
    assert (ids == tokenizer.convert_tokens_to_ids(POINT_START)).sum() == 1
    assert (ids == tokenizer.convert_tokens_to_ids(POINT_END)).sum() == 1
    n_prompt = len(ds.prompt_ids)
    assert (labels[:n_prompt] == -100).all() and (labels[n_prompt:] == ids[n_prompt:]).all()
    answer = tokenizer.decode(ids[n_prompt:], skip_special_tokens=True)
    parsed = Layout.from_text(answer)
    truth = Layout.from_text(room.layout_text)
    assert (len(parsed.walls), len(parsed.doors), len(parsed.windows), len(parsed.bboxes)) == (
        len(truth.walls), len(truth.doors), len(truth.windows), len(truth.bboxes))
    assert all(isinstance(v, int) for v in (parsed.walls[0].ax, parsed.bboxes[0].scale_x))  # discretized bins
    pc = sample["point_clouds"]
    assert pc.shape[1] == 12 and torch.isfinite(pc).all()
    counts = (pc[:, 9:] > 0).sum(0)
    assert (counts > 0).all()  # furniture, wall and opening voxels all present in the oracle code


def test_code_source_none_gives_black_and_labels_needs_groups(room, tokenizer):
    black = LayoutDataset(_records(room, 1), tokenizer, code_source="none")[0]["point_clouds"]
    assert torch.equal(black[:, 9:], torch.zeros_like(black[:, 9:]))
    with pytest.raises(ValueError, match="has no groups"):
        LayoutDataset(_records(room, 1), tokenizer, code_source="labels")[0]
    with pytest.raises(ValueError, match="code_source must be"):
        LayoutDataset(_records(room, 1), tokenizer, code_source="sam")


def test_collator_pads_tokens_and_nan_rows_and_can_cast_like_spatiallm(room, tokenizer):
    ds = LayoutDataset(_records(room, 2), tokenizer)
    a, b = ds[0], ds[1]
    b = {k: (v[:-5] if k != "point_clouds" else v[:-100]) for k, v in b.items()}
    batch = PointCloudCollator(tokenizer.pad_token_id, point_dtype=torch.bfloat16)([a, b])
    assert batch["input_ids"].shape == (2, a["input_ids"].shape[0])
    assert (batch["labels"][1, -5:] == -100).all() and (batch["attention_mask"][1, -5:] == 0).all()
    assert batch["point_clouds"].dtype == torch.bfloat16
    assert torch.isnan(batch["point_clouds"][1, -100:]).all()
    assert not torch.isnan(batch["point_clouds"][0]).any()


def test_collator_feeds_a_wrapped_host_through_one_trainer_step(room, tokenizer, tmp_path, host):
    from transformers import Trainer, TrainingArguments

    rgbb.wrap(host)
    ds = LayoutDataset(_records(room, 2), tokenizer)
    before = {k: v.clone() for k, v in rgbb.get_plugin(host).state_dict().items()}
    args = TrainingArguments(
        output_dir=str(tmp_path), per_device_train_batch_size=2, max_steps=1, learning_rate=1e-2,
        report_to="none", use_cpu=True, save_strategy="no", logging_steps=1, remove_unused_columns=False,
    )
    trainer = Trainer(model=host, args=args, train_dataset=ds, data_collator=PointCloudCollator(tokenizer.pad_token_id))
    trainer.train()
    assert np.isfinite(trainer.state.log_history[0]["loss"])
    after = rgbb.get_plugin(host).state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # the adapter was trained
