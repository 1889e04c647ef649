"""Step 1 of the benchmark's data flow: scenes, answer targets, tokenizer, datasets and the collator.

Data flow per scene (as SpatialLM): PLY + per-point labels -> :class:`~spatiallm_rgbb.data.LayoutDataset`
(positive shift, grid sampling at 32 m / num_bins with the code carried through voxelization, discretized target)
-> rows ``[grid(3), xyz(3), rgb(3), code(3)]``; raw variants get the first 9 columns only (SpatialLM's own rows).

The answer target (``BenchConfig.target``): ``"all"`` (walls, doors, windows, boxes; SpatialLM's ``all`` prompt),
``"arch"`` (walls, doors, windows; SpatialLM's ``arch`` prompt) or ``"walls"`` (walls only, ``arch`` prompt).
Narrower targets give shorter answers, which a tiny host learns sooner; the ground truth the evaluation reads is
the same narrowed layout (``<out>/reference/gt_<target>/``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable, List, Optional, Sequence

import numpy as np
from transformers import PreTrainedTokenizerFast

from ..data import LayoutDataset, PointCloudCollator, SceneRecord, perturb_groups, random_code, records_from_folder
from ..layout import Layout
from ..models.tokenizer import CHAT_TEMPLATE, build_layout_tokenizer
from ..synth import SceneConfig, write_dataset
from .config import BenchConfig
from .io import write_text
from .variants import Control, Variant

HOST_COLUMNS = 9  # SpatialLM's rows: grid(3), xyz(3), rgb(3)
_RANDOM_CODE_TAG = 7_001
_PERTURB_TAG = 7_002
_SPLIT_TAGS = {"train": 1, "val": 2, "test": 3}
# answer target -> (SpatialLM task prompt, kept layout entity lists)
TARGETS = {"all": ("all", ("walls", "doors", "windows", "bboxes")),
           "arch": ("arch", ("walls", "doors", "windows")),
           "walls": ("arch", ("walls",))}

Log = Callable[[str], None]


# ============================================================================================== scenes
def scene_config(cfg: BenchConfig) -> SceneConfig:
    """The generator's :class:`~spatiallm_rgbb.synth.SceneConfig` for this benchmark."""
    base = {"tiny": SceneConfig.tiny, "default": SceneConfig.default, "reading": SceneConfig.reading}[cfg.scene_preset]()
    return base.replace(**cfg.scene_overrides) if cfg.scene_overrides else base


def data_dir_of(cfg: BenchConfig) -> Path:
    return Path(cfg.data_dir) if cfg.data_dir else Path(cfg.out_dir) / "data"


def prepare_data(cfg: BenchConfig, log: Log = print) -> Path:
    """Generate the scenes under the data folder unless a dataset from the same generator call is already there.

    Raises:
        ValueError: the folder holds a dataset written with other arguments (it is never overwritten).
    """
    root = data_dir_of(cfg)
    sc = scene_config(cfg)
    want = {"seed": int(cfg.data_seed), "n_scenes": int(cfg.n_scenes), "split": list(cfg.split), "config": sc.to_dict()}
    meta = root / "config.json"
    if meta.is_file():
        have = json.loads(meta.read_text())
        have_cmp = {k: have.get(k) for k in want}
        if json.loads(json.dumps(have_cmp)) != json.loads(json.dumps(want)):
            if cfg.data_dir:
                log(f"using the existing dataset {root} as given (written with other generator arguments)")
                return root
            raise ValueError(
                f"{root} holds a dataset written with other generator arguments ({meta}); remove it or choose "
                "another --out / --data folder"
            )
        return root
    if cfg.data_dir and (root / "split.csv").is_file():
        return root  # a user's own dataset in the same layout
    t0 = time.perf_counter()
    write_dataset(root, cfg.n_scenes, cfg.data_seed, sc, split=cfg.split)
    log(f"wrote {cfg.n_scenes} scenes to {root} in {time.perf_counter() - t0:.1f} s")
    return root


def target_layout(layout: Layout, target: str) -> Layout:
    """``layout`` narrowed to the entity kinds of ``target`` (a copy; see the module docstring)."""
    if target not in TARGETS:
        raise ValueError(f"unknown benchmark target {target!r}; expected one of {sorted(TARGETS)}")
    keep = TARGETS[target][1]
    out = layout.copy()
    for name in ("walls", "doors", "windows", "bboxes"):
        if name not in keep:
            setattr(out, name, [])
    return out


def gt_dir_of(cfg: BenchConfig) -> Path:
    """The ground-truth layout folder the evaluation reads (the data's ``layout/`` for the ``all`` target)."""
    if cfg.target == "all":
        return data_dir_of(cfg) / "layout"
    return Path(cfg.out_dir) / "reference" / f"gt_{cfg.target}"


def split_records(root: Path, split: str, limit: Optional[int] = None, cfg: Optional[BenchConfig] = None) -> list:
    """Records of one split (the first ``limit`` in split.csv order); with a narrowed ``cfg.target`` their layouts
    point at the narrowed ground truth (written on first use)."""
    recs = records_from_folder(root, split)
    recs = recs[:limit] if limit is not None else recs
    if cfg is None or cfg.target == "all":
        return recs
    gt = gt_dir_of(cfg)
    out = []
    for rec in recs:
        path = gt / f"{rec.scene_id}.txt"
        if not path.is_file():
            write_text(path, target_layout(Layout.from_file(str(rec.layout_path)), cfg.target).to_text() + "\n")
        out.append(dataclasses.replace(rec, layout=None, layout_path=path))
    return out


def write_split_metadata(root: Path, scene_ids: Sequence[str], path: Path) -> Path:
    """A copy of ``metadata.csv`` restricted to ``scene_ids`` (in that order), for :func:`evaluate`."""
    src = root / "metadata.csv"
    ids = list(scene_ids)
    if src.is_file():
        with open(src, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            rows = {r["id"]: r for r in reader}
            fields = reader.fieldnames
        missing = [i for i in ids if i not in rows]
        if missing:
            raise ValueError(f"{src} lists no row for scenes {missing[:10]}")
        out_rows = [rows[i] for i in ids]
    else:
        fields, out_rows = ["id"], [{"id": i} for i in ids]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(out_rows)
    return path


# ============================================================================================== controls
def _scene_rng(tag: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng([tag, _SPLIT_TAGS.get(split, 9), int(index)])


def random_code_control(split: str) -> Callable[[np.ndarray, int], np.ndarray]:
    """Dataset control: the scene's groups randomly permuted over its points (same counts per colour); fixed per
    scene (seeded by split and index), the same for every model seed."""
    return lambda groups, index: random_code(groups, _scene_rng(_RANDOM_CODE_TAG, split, index))


def perturb_control(fraction: float, split: str) -> Callable[[np.ndarray, int], np.ndarray]:
    """Dataset control: ``fraction`` of the points re-coloured to a random other group (seeded per scene)."""
    return lambda groups, index: perturb_groups(groups, fraction, _scene_rng(_PERTURB_TAG, split, index))


def make_dataset(variant: Variant, records: list, tokenizer, cfg: BenchConfig, split: str,
                 control: Optional[Control] = None) -> LayoutDataset:
    """The :class:`~spatiallm_rgbb.data.LayoutDataset` a variant trains or is evaluated on."""
    code_source = "labels" if variant.uses_code else "none"
    fn = None
    intensity = 1.0
    if variant.code == "random":
        fn = random_code_control(split)
    if control is not None:
        if not variant.uses_code:
            raise ValueError(f"control {control.name} needs a variant whose input carries the code, not {variant.name}")
        if control.kind == "perturb":
            base = fn
            pert = perturb_control(control.value, split)
            fn = pert if base is None else (lambda g, i: pert(base(g, i), i))
        else:
            intensity = control.value
    return LayoutDataset(records, tokenizer, code_source=code_source, num_bins=cfg.num_bins, control=fn,
                         intensity=intensity, detect_type=TARGETS[cfg.target][0])


class BenchCollator:
    """:class:`~spatiallm_rgbb.data.PointCloudCollator`, keeping only SpatialLM's 9 columns for raw variants."""

    def __init__(self, pad_token_id: int, keep_code: bool) -> None:
        self.inner = PointCloudCollator(pad_token_id)
        self.keep_code = bool(keep_code)

    def __call__(self, samples):
        batch = self.inner(samples)
        if not self.keep_code:
            batch["point_clouds"] = batch["point_clouds"][..., :HOST_COLUMNS]
        return batch


# ============================================================================================== one variant's data
@dataclasses.dataclass
class TaskData:
    """What every condition of a task reads: the records, datasets, tokenizer and evaluation paths."""

    tokenizer: Any
    train_recs: list
    test_recs: list
    train_ds: Any
    test_ds: Any
    meta_csv: Path
    gt_dir: Path
    prep_s: float


def load_task_data(cfg: BenchConfig, variant: Variant, preload: bool = True) -> TaskData:
    """Tokenizer, records and datasets of ``variant`` on the benchmark's train / test split; with ``preload``
    every sample is preprocessed now (once, outside any timed training; ``prep_s`` says how long)."""
    root = data_dir_of(cfg)
    tokenizer = load_tokenizer(Path(cfg.out_dir))
    train_recs = split_records(root, "train", cfg.max_train_scenes, cfg)
    test_recs = split_records(root, "test", cfg.max_test_scenes, cfg)
    train_ds = make_dataset(variant, train_recs, tokenizer, cfg, "train")
    test_ds = make_dataset(variant, test_recs, tokenizer, cfg, "test")
    t0 = time.perf_counter()
    for ds in (train_ds, test_ds) if preload else ():
        for i in range(len(ds)):
            ds[i]
    return TaskData(tokenizer, train_recs, test_recs, train_ds, test_ds, Path(cfg.out_dir) / "test_metadata.csv",
                    gt_dir_of(cfg), time.perf_counter() - t0)


# ============================================================================================== tokenizer
def load_tokenizer(out_dir: Path) -> PreTrainedTokenizerFast:
    """The layout tokenizer saved by :func:`prepare_tokenizer` (with the ChatML template)."""
    tok = PreTrainedTokenizerFast.from_pretrained(str(Path(out_dir) / "tokenizer"))
    if not getattr(tok, "chat_template", None):
        tok.chat_template = CHAT_TEMPLATE
    return tok


def prepare_tokenizer(out_dir: Path) -> PreTrainedTokenizerFast:
    """Build the offline layout tokenizer once and save it under ``out_dir/tokenizer`` (every task loads it)."""
    path = Path(out_dir) / "tokenizer"
    if not (path / "tokenizer.json").is_file():
        tok = build_layout_tokenizer()
        tok.save_pretrained(str(path))
    return load_tokenizer(Path(out_dir))


def scene_offset(record: SceneRecord) -> np.ndarray:
    """The positive shift of a loaded record: the minimum of its points (metres, (3,))."""
    return np.asarray(record.points, dtype=np.float64).min(axis=0)


__all__: List[str] = [
    "HOST_COLUMNS", "TARGETS", "BenchCollator", "TaskData", "data_dir_of", "gt_dir_of", "load_task_data",
    "load_tokenizer", "make_dataset", "perturb_control", "prepare_data", "prepare_tokenizer", "random_code_control", "scene_config", "scene_offset",
    "split_records", "target_layout", "write_split_metadata",
]
