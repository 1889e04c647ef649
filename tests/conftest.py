"""Shared fixtures: the tiny reference host, its tokenizer, and small seeded scenes in SpatialLM's row format."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# one intra-op thread: the test models are tiny, and on a busy 2-core machine two threads spin-wait (~10x slower)
torch.set_num_threads(1)

from scenes import make_scene  # noqa: E402


@pytest.fixture(scope="session")
def tokenizer():
    from spatiallm_rgbb.models.tokenizer import build_layout_tokenizer

    return build_layout_tokenizer()


@pytest.fixture()
def host(tokenizer):
    """A fresh tiny reference host (seed 0, eval mode)."""
    from spatiallm_rgbb.models.reference import build_reference_host

    model, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=0)
    return model


@pytest.fixture()
def prompt(tokenizer):
    """Tokenized SpatialLM prompt (batch 1): ``input_ids`` and ``attention_mask``."""
    from spatiallm_rgbb.models.tokenizer import build_prompt

    return dict(tokenizer(build_prompt(tokenizer), return_tensors="pt"))


@pytest.fixture()
def scene():
    return make_scene()
