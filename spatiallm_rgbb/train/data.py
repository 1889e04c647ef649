"""A minimal in-memory scene dataset and its collator, for tests and small examples.

This is *not* SpatialLM's SFT data pipeline (that lives in :mod:`spatiallm_rgbb.data`): it holds already
preprocessed scenes in memory and builds one single-turn SpatialLM prompt per scene, enough to drive the stock
``transformers.Trainer``.

A sample is a dict:

* ``point_cloud``: (N, 9 or 12) float rows ``[grid(3), xyz(3), rgb(3)(, code(3))]`` (numpy or torch);
* ``answer``: the target layout text (what the model should write after the prompt);
* optional ``detect_type`` (``"all"`` / ``"arch"`` / ``"object"``) and ``categories`` (list of str).

The collator returns ``input_ids`` (B, T), ``attention_mask`` (B, T), ``labels`` (B, T) (-100 over the prompt and
the padding) and ``point_clouds`` (B, N_max, C) float32 with NaN rows padding the shorter scenes, the host's
padding convention.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..models.tokenizer import build_prompt

IGNORE_INDEX = -100


def _rows(value: Any, index: int) -> torch.Tensor:
    rows = torch.as_tensor(np.asarray(value) if not isinstance(value, torch.Tensor) else value).float()
    if rows.ndim != 2 or rows.shape[1] not in (9, 12):
        raise ValueError(
            f"sample {index}: point_cloud must have shape (N, 9) or (N, 12) ([grid, xyz, rgb(, code)]), "
            f"got {tuple(rows.shape)}"
        )
    if rows.shape[0] == 0:
        raise ValueError(f"sample {index}: point_cloud has 0 rows")
    return rows


class InMemorySceneDataset(Dataset):
    """A list of preprocessed scenes held in memory (see the module docstring for the sample format)."""

    def __init__(self, samples: Sequence[Mapping[str, Any]]):
        self.samples: List[Dict[str, Any]] = []
        for i, s in enumerate(samples):
            missing = [k for k in ("point_cloud", "answer") if k not in s]
            if missing:
                raise ValueError(f"sample {i} lacks {missing}; a sample needs 'point_cloud' and 'answer'")
            if not isinstance(s["answer"], str):
                raise ValueError(f"sample {i}: 'answer' must be a str, got {type(s['answer']).__name__}")
            item = dict(s)
            item["point_cloud"] = _rows(s["point_cloud"], i)
            self.samples.append(item)
        widths = {s["point_cloud"].shape[1] for s in self.samples}
        if len(widths) > 1:
            raise ValueError(f"all samples need the same number of point columns, got {sorted(widths)}")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        return self.samples[index]


class MinimalSceneCollator:
    """Tokenize prompt + answer per scene, mask the prompt in the labels, NaN-pad the point clouds.

    Args:
        tokenizer: a fast tokenizer with SpatialLM's point tokens and a chat template
            (:func:`spatiallm_rgbb.models.tokenizer.build_layout_tokenizer`).
        code_template: the reference code text placed in the prompt (SpatialLM's ``code_template.txt``).
        detect_type: default task when a sample has none.
        max_length: truncate the answer so prompt + answer fit (None: no truncation).
    """

    def __init__(self, tokenizer, code_template: str = "", detect_type: str = "all", max_length: Optional[int] = None):
        self.tokenizer = tokenizer
        self.code_template = code_template
        self.detect_type = detect_type
        self.max_length = max_length
        if tokenizer.pad_token_id is None:
            raise ValueError("the tokenizer has no pad token; set tokenizer.pad_token first")

    def encode(self, sample: Mapping[str, Any]) -> Dict[str, List[int]]:
        """One sample -> ``input_ids`` and ``labels`` lists (labels -100 over the prompt)."""
        prompt = build_prompt(
            self.tokenizer,
            sample.get("detect_type", self.detect_type),
            sample.get("categories", ()),
            self.code_template,
        )
        prompt_ids = self.tokenizer(prompt, add_special_tokens=False)["input_ids"]
        answer_ids = self.tokenizer(sample["answer"], add_special_tokens=False)["input_ids"]
        answer_ids = answer_ids + [self.tokenizer.eos_token_id]
        if self.max_length is not None:
            room = self.max_length - len(prompt_ids)
            if room < 1:
                raise ValueError(f"the prompt alone has {len(prompt_ids)} tokens, more than max_length {self.max_length}")
            answer_ids = answer_ids[:room]
        return {"input_ids": prompt_ids + answer_ids, "labels": [IGNORE_INDEX] * len(prompt_ids) + answer_ids}

    def __call__(self, samples: Sequence[Mapping[str, Any]]) -> Dict[str, torch.Tensor]:
        if not samples:
            raise ValueError("cannot collate an empty batch")
        encoded = [self.encode(s) for s in samples]
        length = max(len(e["input_ids"]) for e in encoded)
        pad = self.tokenizer.pad_token_id
        input_ids = torch.full((len(samples), length), pad, dtype=torch.long)
        labels = torch.full((len(samples), length), IGNORE_INDEX, dtype=torch.long)
        attention = torch.zeros((len(samples), length), dtype=torch.long)
        for i, e in enumerate(encoded):
            n = len(e["input_ids"])
            input_ids[i, :n] = torch.tensor(e["input_ids"])
            labels[i, :n] = torch.tensor(e["labels"])
            attention[i, :n] = 1
        clouds = [_rows(s["point_cloud"], i) for i, s in enumerate(samples)]
        widths = {c.shape[1] for c in clouds}
        if len(widths) > 1:
            raise ValueError(f"scenes of one batch need the same number of point columns, got {sorted(widths)}")
        n_max = max(c.shape[0] for c in clouds)
        point_clouds = torch.full((len(samples), n_max, clouds[0].shape[1]), float("nan"))
        for i, c in enumerate(clouds):
            point_clouds[i, : c.shape[0]] = c
        return {"input_ids": input_ids, "attention_mask": attention, "labels": labels, "point_clouds": point_clouds}
