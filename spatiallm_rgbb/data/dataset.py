"""A torch Dataset over (point cloud, layout) pairs and a collator, ready for ``transformers.Trainer``.

Each sample is built the way SpatialLM builds its SFT samples:

1. the cloud is preprocessed like SpatialLM's inference (positive shift, colours to [-1, 1], grid sampling at
   32 m / num_bins) with the RGBB code carried through voxelization (:func:`preprocess_point_cloud`);
2. the ground-truth layout (metric units, input frame) is moved by the same shift and discretized with the
   host's ``num_bins`` - the text the model learns to write;
3. the prompt is SpatialLM's user message (``<|point_start|><|point_pad|><|point_end|>`` + task prompt + code
   template) in the host tokenizer's chat template, the answer is the layout text closed by the end-of-turn
   token; labels are -100 on the prompt.

The collator right-pads token sequences and pads point clouds with NaN rows (the host drops NaN rows per sample).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Union

import numpy as np
import torch

from ..layout import Layout
from .oracle import DEFAULT_BOX_MARGIN
from .ply import load_labels, read_point_cloud
from .preprocess import DEFAULT_NUM_BINS, grid_size_for, preprocess_point_cloud

IGNORE_INDEX = -100
CodeSource = Union[str, Callable[[np.ndarray, Layout], np.ndarray]]


@dataclass
class SceneRecord:
    """One training pair. Give arrays, or file paths read on access.

    Attributes:
        scene_id: a name for messages.
        points: (N, 3) metres, or None to read ``pcd_path``.
        colors: (N, 3) 0..255, or None.
        layout: a :class:`Layout` in metric units (input frame), layout text, or None to read ``layout_path``.
        groups: (N,) group ids (for ``code_source="labels"``), or None to read ``labels_path``.
    """

    scene_id: str
    points: Optional[np.ndarray] = None
    colors: Optional[np.ndarray] = None
    layout: Union[Layout, str, None] = None
    groups: Optional[np.ndarray] = None
    pcd_path: Optional[Path] = None
    layout_path: Optional[Path] = None
    labels_path: Optional[Path] = None
    extra: Dict[str, Any] = field(default_factory=dict)

    def load(self, strict_layout: bool = True) -> "SceneRecord":
        """A copy with every field read from disk where only a path was given.

        The ground-truth layout is parsed strictly by default: a malformed line (a target the model
        would silently not learn) raises :class:`~spatiallm_rgbb.layout.LayoutParseError` naming the
        scene or file and the line; ``strict_layout=False`` skips such lines with a warning.

        Raises:
            FileNotFoundError / ValueError / TypeError naming the scene and the file or field.
        """
        points, colors, groups, layout = self.points, self.colors, self.groups, self.layout
        where = f"scene {self.scene_id}"
        if points is None:
            if self.pcd_path is None:
                raise ValueError(f"{where}: neither points nor pcd_path given")
            cloud = read_point_cloud(self.pcd_path)
            points, colors = cloud.points, cloud.colors
        points = _array(points, where, "points", (None, 3))
        if colors is not None:
            colors = _array(colors, where, "colors", (len(points), 3))
        if layout is None:
            if self.layout_path is None:
                raise ValueError(f"{where}: neither layout nor layout_path given")
            layout = Layout.from_file(str(self.layout_path), strict=strict_layout)
        elif isinstance(layout, str):
            layout = Layout.from_text(layout, source=where, strict=strict_layout)
        elif not isinstance(layout, Layout):
            raise TypeError(f"{where}: layout must be a Layout, layout text or None, got {type(layout).__name__}")
        if groups is None and self.labels_path is not None:
            groups = load_labels(self.labels_path, num_points=len(points))
        if groups is not None:
            groups = _array(groups, where, "groups", (len(points),))
        return SceneRecord(self.scene_id, points, colors, layout, groups, extra=dict(self.extra))


def _array(value: Any, where: str, name: str, shape: tuple) -> np.ndarray:
    """``value`` as a numeric numpy array of ``shape`` (None = any length); errors name the record and field."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{where}: {name} is not an array ({exc})") from None
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"{where}: {name} must be numeric, got dtype {arr.dtype}")
    expected = "(" + ", ".join("N" if d is None else str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"
    if arr.ndim != len(shape) or any(d is not None and d != a for d, a in zip(shape, arr.shape)):
        raise ValueError(f"{where}: {name} has shape {arr.shape}, expected {expected}")
    return arr


def records_from_folder(root: Union[str, Path], split: Optional[str] = None) -> List[SceneRecord]:
    """Records of a folder laid out as ``pcd/<id>.ply``, ``layout/<id>.txt``, optional ``labels/<id>.npy``
    and ``split.csv`` (``scene_id,split``, or SpatialLM's ``id,split``) - the synthetic benchmark's format.

    Args:
        root: the dataset folder.
        split: keep only this split (needs ``split.csv``); None keeps every scene with a PLY file.
    Raises:
        FileNotFoundError / NotADirectoryError / ValueError naming the folder, ``split.csv`` (and its
        row) or the scenes whose PLY or layout file is missing - checked here, before any training.
    """
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"dataset folder {str(root)!r} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"dataset folder {str(root)!r} is not a folder")
    if split is not None:
        ids = _split_ids(root / "split.csv", split)
    else:
        ids = sorted(p.stem for p in (root / "pcd").glob("*.ply"))
        if not ids:
            raise FileNotFoundError(f"no PLY files under {root / 'pcd'}")
    missing = [f"{sid} ({kind})" for sid in ids for kind, path in
               (("pcd", root / "pcd" / f"{sid}.ply"), ("layout", root / "layout" / f"{sid}.txt")) if not path.is_file()]
    if missing:
        raise FileNotFoundError(
            f"dataset {str(root)!r}: {len(missing)} missing file(s) pcd/<id>.ply or layout/<id>.txt: "
            f"{missing[:10]}{' ...' if len(missing) > 10 else ''}"
        )
    records = []
    for sid in ids:
        labels = root / "labels" / f"{sid}.npy"
        records.append(
            SceneRecord(
                sid,
                pcd_path=root / "pcd" / f"{sid}.ply",
                layout_path=root / "layout" / f"{sid}.txt",
                labels_path=labels if labels.is_file() else None,
            )
        )
    return records


def _split_ids(split_file: Path, split: str) -> List[str]:
    """Scene ids of ``split`` in ``split.csv`` (columns ``scene_id`` or SpatialLM's ``id``, and ``split``); errors
    name the file and row."""
    if not split_file.is_file():
        raise FileNotFoundError(f"{split_file} not found: split={split!r} needs a split.csv (scene_id,split or "
                                "id,split)")
    try:
        with open(split_file, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            columns = reader.fieldnames or []
            id_column = "scene_id" if "scene_id" in columns else "id"
            if id_column not in columns or "split" not in columns:
                raise ValueError(f"{split_file} needs columns 'scene_id' (or SpatialLM's 'id') and 'split'; header is "
                                 f"{columns}")
            ids = []
            for number, row in enumerate(reader, start=2):
                sid = row[id_column]
                if row["split"] != split:
                    continue
                if not isinstance(sid, str) or not sid or sid in (".", "..") or "/" in sid or "\\" in sid \
                        or "\x00" in sid:
                    raise ValueError(f"{split_file} row {number}: scene_id {sid!r} is not a plain file name")
                ids.append(sid)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{split_file} is not a readable CSV: {exc}") from None
    if not ids:
        raise ValueError(f"{split_file} lists no scene of split {split!r}")
    return ids


def training_layout_text(layout: Layout, offset: np.ndarray, num_bins: int) -> str:
    """The target text: the metric layout moved by the positive shift and discretized with ``num_bins``."""
    shifted = layout.copy()
    shifted.translate(-np.asarray(offset, dtype=float))
    shifted.discretize(num_bins)
    return shifted.to_text()


class LayoutDataset(torch.utils.data.Dataset):
    """SpatialLM-style SFT samples with the RGBB code (see the module docstring).

    Args:
        records: the scenes.
        tokenizer: the host's tokenizer (with the point tokens and a chat template).
        code_source: ``"oracle"`` (from the layout), ``"labels"`` (the record's groups), ``"none"`` (all black,
            code columns of zeros), or a callable ``(points, layout) -> (N,) groups``.
        num_bins: the host's ``config.point_config["num_bins"]``.
        detect_type: SpatialLM's task prompt: ``"all"``, ``"arch"`` or ``"object"``.
        code_template: the reference code appended to the prompt (SpatialLM ships a dataclass template).
        control: optional ``(groups, index) -> groups`` applied after the source (random code, perturbation...).
        intensity: code intensity s in (0, 1].
        max_length: raise if a sample's token count exceeds it (SpatialLM's ``cutoff_len``); None: no limit.
        cache: keep preprocessed samples in memory after the first access.
        box_margin: with ``code_source="oracle"``: metres added to each box's half-extents (see
            :mod:`spatiallm_rgbb.data.oracle`, which validates it; default ``DEFAULT_BOX_MARGIN``, 3 cm).
        augment: SpatialLM's training augmentation (:mod:`spatiallm_rgbb.data.augment`: z-rotation, scale
            U(0.75, 1.25), boxes with <= 100 points dropped, train-mode grid sampling), drawn fresh at every access
            (so every epoch differs); the code is computed before it and follows its points. Off by default
            (evaluation: SpatialLM's inference preprocessing). Samples are then not cached, only the loaded scenes.
        random_rotation: with ``augment``: any z angle (SpatialLM's ``random_rotation``), else 90-degree steps.
        seed: with ``augment``: the augmentation's seed (mixed with the index, the access count and the
            DataLoader worker's torch seed).
    """

    def __init__(
        self,
        records: Sequence[SceneRecord],
        tokenizer,
        code_source: CodeSource = "oracle",
        num_bins: int = DEFAULT_NUM_BINS,
        detect_type: str = "all",
        code_template: str = "",
        control: Optional[Callable[[np.ndarray, int], np.ndarray]] = None,
        intensity: float = 1.0,
        max_length: Optional[int] = None,
        cache: bool = True,
        box_margin: float = DEFAULT_BOX_MARGIN,
        augment: bool = False,
        random_rotation: bool = False,
        seed: int = 0,
    ) -> None:
        from ..models.tokenizer import build_prompt

        if not (callable(code_source) or code_source in ("oracle", "labels", "none")):
            raise ValueError(f"code_source must be 'oracle', 'labels', 'none' or a callable, got {code_source!r}")
        records = list(records)
        for i, r in enumerate(records):
            if not isinstance(r, SceneRecord):
                raise TypeError(f"records[{i}] must be a SceneRecord, got {type(r).__name__}")
        grid_size_for(num_bins)  # validates num_bins
        if isinstance(intensity, bool) or not isinstance(intensity, (int, float)) or not 0.0 < intensity <= 1.0:
            raise ValueError(f"intensity must be a number in (0, 1], got {intensity!r}")
        if max_length is not None and (isinstance(max_length, bool) or not isinstance(max_length, int) or max_length < 1):
            raise ValueError(f"max_length must be a positive int or None, got {max_length!r}")
        if control is not None and not callable(control):
            raise TypeError(f"control must be a callable (groups, index) -> groups, got {type(control).__name__}")
        self.records = records
        self.tokenizer = tokenizer
        self.code_source = code_source
        self.num_bins = int(num_bins)
        self.control = control
        self.intensity = float(intensity)
        self.max_length = max_length
        self.box_margin = box_margin
        for name, flag in (("augment", augment), ("random_rotation", random_rotation)):
            if not isinstance(flag, bool):
                raise TypeError(f"{name} must be True or False, got {flag!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.augment, self.random_rotation, self.seed = augment, random_rotation, seed
        self._draws: Dict[int, int] = {}
        self._scenes: Optional[Dict[int, tuple]] = {} if cache and augment else None
        self._cache: Optional[Dict[int, Dict[str, torch.Tensor]]] = {} if cache and not augment else None
        self.prompt_ids = tokenizer(build_prompt(tokenizer, detect_type, code_template=code_template), add_special_tokens=False)["input_ids"]
        self.end_ids = tokenizer(tokenizer.eos_token, add_special_tokens=False)["input_ids"]

    def __len__(self) -> int:
        return len(self.records)

    def groups_for(self, record: SceneRecord) -> Optional[np.ndarray]:
        """The per-point group ids of a loaded record from the configured source (None for all black)."""
        if self.code_source == "none":
            return None
        if self.code_source == "oracle":
            from .oracle import oracle_groups

            return oracle_groups(record.points, record.layout, box_margin=self.box_margin)
        if self.code_source == "labels":
            if record.groups is None:
                raise ValueError(f"scene {record.scene_id}: code_source='labels' but the record has no groups/labels_path")
            return np.asarray(record.groups)
        groups = np.asarray(self.code_source(record.points, record.layout))
        if groups.shape != (len(record.points),):
            raise ValueError(
                f"scene {record.scene_id}: code_source returned groups of shape {groups.shape}, "
                f"expected ({len(record.points)},)"
            )
        return groups

    def _scene(self, index: int) -> tuple:
        """``(loaded record, (N,) groups)`` of ``index``, before any augmentation (kept when augmenting+caching)."""
        if self._scenes is not None and index in self._scenes:
            return self._scenes[index]
        record = self.records[index].load()
        groups = self.groups_for(record)
        if groups is not None and self.control is not None:
            groups = self.control(groups, index)
        if groups is None:
            groups = np.zeros(len(record.points), dtype=np.int64)
        if self._scenes is not None:
            self._scenes[index] = (record, groups)
        return record, groups

    def _rng(self, index: int) -> np.random.Generator:
        """A fresh generator per access: (seed, index, access count, the DataLoader worker's torch seed)."""
        draw = self._draws.get(index, 0)
        self._draws[index] = draw + 1
        return np.random.default_rng([self.seed, index, draw, torch.initial_seed() % (2 ** 32)])

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        if self._cache is not None and index in self._cache:
            return self._cache[index]
        record, groups = self._scene(index)
        points, layout, rng = record.points, record.layout, None
        if self.augment:
            from .augment import augment_scene

            rng = self._rng(index)
            points, layout, _ = augment_scene(points, layout, rng, self.random_rotation)
        pre = preprocess_point_cloud(
            points,
            record.colors,
            groups=groups,
            num_bins=self.num_bins,
            rule="kept" if self.augment else "majority",
            intensity=self.intensity,
            where=f"scene {record.scene_id}",
            sample_rng=rng,
        )
        answer = training_layout_text(layout, pre.offset, self.num_bins)
        answer_ids = self.tokenizer(answer, add_special_tokens=False)["input_ids"] + self.end_ids
        input_ids = self.prompt_ids + answer_ids
        if self.max_length is not None and len(input_ids) > self.max_length:
            raise ValueError(
                f"scene {record.scene_id}: {len(input_ids)} tokens exceed max_length {self.max_length}"
            )
        labels = [IGNORE_INDEX] * len(self.prompt_ids) + answer_ids
        sample = {
            "input_ids": torch.tensor(input_ids, dtype=torch.long),
            "attention_mask": torch.ones(len(input_ids), dtype=torch.long),
            "labels": torch.tensor(labels, dtype=torch.long),
            "point_clouds": torch.as_tensor(np.ascontiguousarray(pre.point_cloud), dtype=torch.float32),
        }
        if self._cache is not None:
            self._cache[index] = sample
        return sample


class PointCloudCollator:
    """Pad a list of samples into a batch for the host.

    Token fields are right-padded (``input_ids`` with the pad id, ``attention_mask`` with 0, ``labels`` with -100);
    ``point_clouds`` (N_i, F) are padded with NaN rows to (B, max N_i, F), which the host drops per sample.

    Args:
        pad_token_id: the tokenizer's pad id.
        point_dtype: cast ``point_clouds`` to this dtype (SpatialLM's collator casts to the compute dtype, e.g.
            bfloat16; grid coordinates above 256 are then not exact, code values always are).
    """

    def __init__(self, pad_token_id: int, point_dtype: Optional[torch.dtype] = None) -> None:
        if pad_token_id is None:
            raise ValueError("pad_token_id is None: give the tokenizer a pad token")
        self.pad_token_id = int(pad_token_id)
        self.point_dtype = point_dtype

    def __call__(self, samples: List[Dict[str, torch.Tensor]]) -> Dict[str, torch.Tensor]:
        if not samples:
            raise ValueError("cannot collate an empty list of samples")
        length = max(s["input_ids"].shape[0] for s in samples)
        points = max(s["point_clouds"].shape[0] for s in samples)
        widths = {s["point_clouds"].shape[1] for s in samples}
        if len(widths) != 1:
            raise ValueError(f"point clouds of one batch must have the same columns, got widths {sorted(widths)}")
        width = widths.pop()

        def pad(t: torch.Tensor, value) -> torch.Tensor:
            return torch.nn.functional.pad(t, (0, length - t.shape[0]), value=value)

        batch = {
            "input_ids": torch.stack([pad(s["input_ids"], self.pad_token_id) for s in samples]),
            "attention_mask": torch.stack([pad(s["attention_mask"], 0) for s in samples]),
            "labels": torch.stack([pad(s["labels"], IGNORE_INDEX) for s in samples]),
        }
        clouds = torch.full((len(samples), points, width), float("nan"))
        for i, s in enumerate(samples):
            clouds[i, : s["point_clouds"].shape[0]] = s["point_clouds"]
        batch["point_clouds"] = clouds.to(self.point_dtype) if self.point_dtype is not None else clouds
        return batch
