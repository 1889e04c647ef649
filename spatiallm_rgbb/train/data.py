"""A minimal in-memory scene dataset and its padding collator, for tests and small examples.

This is *not* SpatialLM's SFT data pipeline (the full dataset / collator belong in :mod:`spatiallm_rgbb.data`): it
holds already preprocessed scenes in memory and builds one single-turn SpatialLM prompt per scene, enough to drive
the stock ``transformers.Trainer``.

A raw sample is a dict:

* ``point_cloud``: (N, 9 or 12) float rows ``[grid(3), xyz(3), rgb(3)(, code(3))]`` (numpy or torch);
* ``answer``: the target layout text (what the model should write after the prompt);
* optional ``detect_type`` (``"all"`` / ``"arch"`` / ``"object"``) and ``categories`` (list of str).

The dataset yields features named like the host's ``forward`` arguments (``input_ids``, ``labels``,
``point_clouds``), so the Trainer's ``remove_unused_columns`` keeps them. The collator returns ``input_ids``
(B, T), ``attention_mask`` (B, T), ``labels`` (B, T) (-100 over the prompt and the padding) and ``point_clouds``
(B, N_max, C) float32 with NaN rows padding the shorter scenes (the host's padding convention).
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..models.tokenizer import build_prompt

IGNORE_INDEX = -100


def _rows(value: Any, where: str) -> torch.Tensor:
    """(N, 9 | 12) float32 rows of one scene; errors name ``where`` (shape, dtype, count, non-finite rows)."""
    if isinstance(value, torch.Tensor):
        arr = value.detach().cpu()
        kind_ok = arr.dtype.is_floating_point
    else:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{where}: point_cloud is not an array ({exc})") from None
        kind_ok = arr.dtype.kind == "f"
    if not kind_ok:
        raise TypeError(
            f"{where}: point_cloud must hold floating-point rows, got dtype {arr.dtype} (integer or bool rows would be "
            "taken as exact values without a check; convert them explicitly)"
        )
    rows = torch.as_tensor(arr).float()
    if rows.ndim != 2 or rows.shape[1] not in (9, 12):
        raise ValueError(
            f"{where}: point_cloud must have shape (N, 9) or (N, 12) ([grid, xyz, rgb(, code)]), got {tuple(rows.shape)}"
        )
    if rows.shape[0] == 0:
        raise ValueError(f"{where}: point_cloud has 0 rows")
    bad = ~torch.isfinite(rows).all(dim=1)
    if bool(bad.any()):
        raise ValueError(
            f"{where}: {int(bad.sum())} of {rows.shape[0]} point_cloud rows have NaN/inf values (first at row "
            f"{int(torch.nonzero(bad)[0, 0])}); NaN rows are the collator's padding, not sample data"
        )
    return rows


def encode_sample(
    tokenizer,
    answer: str,
    detect_type: str = "all",
    categories: Sequence[str] = (),
    code_template: str = "",
    max_length: Optional[int] = None,
) -> Dict[str, List[int]]:
    """SpatialLM prompt + ``answer`` + eos as token ids; ``labels`` are -100 over the prompt.

    Raises:
        ValueError: the prompt alone is longer than ``max_length``.
    """
    prompt = build_prompt(tokenizer, detect_type, categories, code_template)
    prompt_ids = tokenizer(prompt, add_special_tokens=False)["input_ids"]
    answer_ids = tokenizer(answer, add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id]
    if max_length is not None:
        room = int(max_length) - len(prompt_ids)
        if room < 1:
            raise ValueError(f"the prompt alone has {len(prompt_ids)} tokens, max_length is {max_length}")
        answer_ids = answer_ids[:room]
    return {"input_ids": prompt_ids + answer_ids, "labels": [IGNORE_INDEX] * len(prompt_ids) + answer_ids}


class InMemorySceneDataset(Dataset):
    """Preprocessed scenes held in memory, tokenized once (see the module docstring for the sample format).

    Args:
        samples: raw samples.
        tokenizer: a fast tokenizer with SpatialLM's point tokens and chat template.
        code_template: the reference code text placed in every prompt (SpatialLM's ``code_template.txt``).
        detect_type: task of samples that name none.
        max_length: truncate answers so prompt + answer fit (None: no truncation).
    """

    def __init__(
        self,
        samples: Sequence[Mapping[str, Any]],
        tokenizer,
        code_template: str = "",
        detect_type: str = "all",
        max_length: Optional[int] = None,
    ):
        self.features: List[Dict[str, Any]] = []
        for i, s in enumerate(samples):
            if not isinstance(s, Mapping):
                raise TypeError(f"sample {i} must be a dict with 'point_cloud' and 'answer', got {type(s).__name__}")
            missing = [k for k in ("point_cloud", "answer") if k not in s]
            if missing:
                raise ValueError(f"sample {i} lacks {missing}; a sample needs 'point_cloud' and 'answer'")
            if not isinstance(s["answer"], str):
                raise ValueError(f"sample {i}: 'answer' must be a str, got {type(s['answer']).__name__}")
            enc = encode_sample(
                tokenizer, s["answer"], s.get("detect_type", detect_type), s.get("categories", ()), code_template, max_length
            )
            enc["point_clouds"] = _rows(s["point_cloud"], f"sample {i}")
            self.features.append(enc)
        widths = {f["point_clouds"].shape[1] for f in self.features}
        if len(widths) > 1:
            raise ValueError(f"all samples need the same number of point columns, got {sorted(widths)}")

    def __len__(self) -> int:
        return len(self.features)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        return self.features[index]


class MinimalSceneCollator:
    """Right-pad token ids (pad id, labels -100, mask 0) and NaN-pad the point clouds of a batch.

    Args:
        pad_token_id: the tokenizer's pad id.
    """

    def __init__(self, pad_token_id: int):
        if pad_token_id is None:
            raise ValueError("pad_token_id is None; set tokenizer.pad_token first")
        self.pad_token_id = int(pad_token_id)

    def __call__(self, features: Sequence[Mapping[str, Any]]) -> Dict[str, torch.Tensor]:
        if not features:
            raise ValueError("cannot collate an empty batch")
        for i, f in enumerate(features):
            missing = [k for k in ("input_ids", "labels", "point_clouds") if k not in f]
            if missing:
                raise ValueError(f"feature {i} lacks {missing} (got keys {sorted(f)})")
        length = max(len(f["input_ids"]) for f in features)
        b = len(features)
        input_ids = torch.full((b, length), self.pad_token_id, dtype=torch.long)
        labels = torch.full((b, length), IGNORE_INDEX, dtype=torch.long)
        attention = torch.zeros((b, length), dtype=torch.long)
        for i, f in enumerate(features):
            n = len(f["input_ids"])
            if len(f["labels"]) != n:
                raise ValueError(f"feature {i}: {len(f['labels'])} labels for {n} input ids")
            input_ids[i, :n] = torch.as_tensor(f["input_ids"], dtype=torch.long)
            labels[i, :n] = torch.as_tensor(f["labels"], dtype=torch.long)
            attention[i, :n] = 1
        clouds = [_rows(f["point_clouds"], f"feature {i}") for i, f in enumerate(features)]
        widths = {c.shape[1] for c in clouds}
        if len(widths) > 1:
            raise ValueError(f"scenes of one batch need the same number of point columns, got {sorted(widths)}")
        point_clouds = torch.full((b, max(c.shape[0] for c in clouds), clouds[0].shape[1]), float("nan"))
        for i, c in enumerate(clouds):
            point_clouds[i, : c.shape[0]] = c
        return {"input_ids": input_ids, "attention_mask": attention, "labels": labels, "point_clouds": point_clouds}
