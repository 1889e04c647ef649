"""Train / infer / evaluate each benchmark variant and seed; the ``run_bench`` driver.

One *task* is (variant, seed): build the host (seeded), install the Utonia-like encoder if the variant asks,
wrap it or attach the naive fusion, train it with the stock ``transformers.Trainer``, decode every test scene
greedily (one scene per ``generate`` call), write the layouts (metric, input frame) and evaluate them with the
SpatialLM protocol; for variants with controls the same trained model is decoded again under each inference-only
control. A task writes ``runs/<variant>/seed<k>/``: ``result.json`` (summary, timings, parameters, loss history),
``<condition>/pred/*.txt``, ``<condition>/raw/*.txt`` (the decoded text) and ``<condition>/eval.json``.
Finished tasks whose config fingerprint matches are reused, so an interrupted run continues where it stopped.

Data flow per scene (as SpatialLM): PLY + per-point labels -> :class:`~spatiallm_rgbb.data.LayoutDataset`
(positive shift, grid sampling at 32 m / num_bins with the code carried through voxelization, discretized target)
-> rows ``[grid(3), xyz(3), rgb(3), code(3)]``; raw variants get the first 9 columns only (SpatialLM's own rows).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import platform
import shutil
import time
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .config import BenchConfig
from .metrics import summary_metrics
from .variants import Control, Variant, default_controls, get_variants

RESULT_FILE = "result.json"
HOST_COLUMNS = 9  # SpatialLM's rows: grid(3), xyz(3), rgb(3)
_RANDOM_CODE_TAG = 7_001
_PERTURB_TAG = 7_002
_SPLIT_TAGS = {"train": 1, "val": 2, "test": 3}

Log = Callable[[str], None]


# ============================================================================================== data
def scene_config(cfg: BenchConfig):
    """The generator's :class:`~spatiallm_rgbb.synth.SceneConfig` for this benchmark."""
    from ..synth import SceneConfig

    base = SceneConfig.tiny() if cfg.scene_preset == "tiny" else SceneConfig.default()
    return base.replace(**cfg.scene_overrides) if cfg.scene_overrides else base


def data_dir_of(cfg: BenchConfig) -> Path:
    return Path(cfg.data_dir) if cfg.data_dir else Path(cfg.out_dir) / "data"


def prepare_data(cfg: BenchConfig, log: Log = print) -> Path:
    """Generate the scenes under the data folder unless a dataset from the same generator call is already there.

    Raises:
        ValueError: the folder holds a dataset written with other arguments (it is never overwritten).
    """
    from ..synth import write_dataset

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


def split_records(root: Path, split: str, limit: Optional[int] = None) -> list:
    """Records of one split (the first ``limit`` in split.csv order)."""
    from ..data import records_from_folder

    recs = records_from_folder(root, split)
    return recs[:limit] if limit is not None else recs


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


def _scene_rng(tag: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng([tag, _SPLIT_TAGS.get(split, 9), int(index)])


def random_code_control(split: str) -> Callable[[np.ndarray, int], np.ndarray]:
    """Dataset control: the scene's groups randomly permuted over its points (same counts per colour); fixed per
    scene (seeded by split and index), the same for every model seed."""
    from ..data import random_code

    return lambda groups, index: random_code(groups, _scene_rng(_RANDOM_CODE_TAG, split, index))


def perturb_control(fraction: float, split: str) -> Callable[[np.ndarray, int], np.ndarray]:
    """Dataset control: ``fraction`` of the points re-coloured to a random other group (seeded per scene)."""
    from ..data import perturb_groups

    return lambda groups, index: perturb_groups(groups, fraction, _scene_rng(_PERTURB_TAG, split, index))


def make_dataset(variant: Variant, records: list, tokenizer, cfg: BenchConfig, split: str,
                 control: Optional[Control] = None):
    """The :class:`~spatiallm_rgbb.data.LayoutDataset` a variant trains or is evaluated on."""
    from ..data import LayoutDataset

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
                         intensity=intensity)


class BenchCollator:
    """:class:`~spatiallm_rgbb.data.PointCloudCollator`, keeping only SpatialLM's 9 columns for raw variants."""

    def __init__(self, pad_token_id: int, keep_code: bool) -> None:
        from ..data import PointCloudCollator

        self.inner = PointCloudCollator(pad_token_id)
        self.keep_code = bool(keep_code)

    def __call__(self, samples):
        batch = self.inner(samples)
        if not self.keep_code:
            batch["point_clouds"] = batch["point_clouds"][..., :HOST_COLUMNS]
        return batch


# ============================================================================================== models
def load_tokenizer(out_dir: Path):
    from transformers import PreTrainedTokenizerFast

    tok = PreTrainedTokenizerFast.from_pretrained(str(out_dir / "tokenizer"))
    from ..models.tokenizer import CHAT_TEMPLATE

    if not getattr(tok, "chat_template", None):
        tok.chat_template = CHAT_TEMPLATE
    return tok


def prepare_tokenizer(out_dir: Path):
    """Build the offline layout tokenizer once and save it under ``out_dir/tokenizer`` (every task loads it)."""
    from ..models.tokenizer import build_layout_tokenizer

    path = out_dir / "tokenizer"
    if not (path / "tokenizer.json").is_file():
        tok = build_layout_tokenizer()
        tok.save_pretrained(str(path))
    return load_tokenizer(out_dir)


def _utonia_kwargs(point_config: Dict[str, Any]) -> Dict[str, Any]:
    import inspect

    from ..models.utonia_like import UtoniaLike

    allowed = set(inspect.signature(UtoniaLike).parameters)
    return {k: v for k, v in point_config.items() if k in allowed}


def build_host(backbone: str, tokenizer, cfg: BenchConfig, seed: int):
    """The reference host with seeded random weights (identical host weights for one seed across variants) and
    the Utonia-like encoder installed when ``backbone == "utonia"``."""
    import torch

    import spatiallm_rgbb

    from ..models.reference import build_reference_host

    point_overrides = {"num_bins": int(cfg.num_bins), **cfg.point_overrides}
    model, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=seed, point_overrides=point_overrides,
                                    llm_overrides=cfg.llm_overrides)
    if backbone == "utonia":
        from ..models.utonia_like import utonia_like_tiny

        torch.manual_seed(seed + 100_003)
        encoder = utonia_like_tiny(**_utonia_kwargs(dict(model.config.point_config)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            spatiallm_rgbb.swap_backbone(model, "utonia", module=encoder)
    return model


def build_variant_model(variant: Variant, tokenizer, cfg: BenchConfig, seed: int):
    """The host of ``variant``: seeded random weights, or the pretrained host of its encoder when
    ``cfg.pretrain_steps > 0`` (:func:`pretrain_host` must have run); then wrapped / naive fusion attached
    (seeded). Returns the model in train mode."""
    import torch

    import spatiallm_rgbb

    model = build_host(variant.backbone, tokenizer, cfg, seed)
    if cfg.pretrain_steps > 0:
        load_pretrained(model, cfg, variant.backbone)
    torch.manual_seed(seed + 200_003)
    if variant.fusion == "point":
        base = spatiallm_rgbb.RGBBConfig.from_dict({**spatiallm_rgbb.RGBBConfig().to_dict(), **cfg.base_rgbb})
        spatiallm_rgbb.wrap(model, variant.rgbb_config(base))
    elif variant.fusion == "naive":
        from .naive_fusion import attach_naive_fusion

        attach_naive_fusion(model, width_factor=cfg.naive_width_factor)
    model.train()
    return model


# ============================================================================================== pretraining
PRETRAIN_WEIGHTS = "model.safetensors"
PRETRAIN_RESULT = "pretrain.json"


def pretrain_dir(cfg: BenchConfig, backbone: str) -> Path:
    return Path(cfg.out_dir) / "pretrained" / backbone


def needed_backbones(cfg: BenchConfig) -> List[str]:
    """The encoders the planned variants use (each gets one pretrained host)."""
    return sorted({v.backbone for v in get_variants(cfg.variants)})


def load_pretrain_result(cfg: BenchConfig, backbone: str) -> Optional[Dict[str, Any]]:
    """The finished pretraining of ``backbone`` for this config (fingerprint match and weights present), or None."""
    d = pretrain_dir(cfg, backbone)
    if not (d / PRETRAIN_RESULT).is_file() or not (d / PRETRAIN_WEIGHTS).is_file():
        return None
    data = json.loads((d / PRETRAIN_RESULT).read_text())
    return data if data.get("pretrain_fingerprint") == cfg.pretrain_fingerprint() else None


def load_pretrained(model, cfg: BenchConfig, backbone: str) -> None:
    """Load the pretrained host weights of ``backbone`` into ``model`` (every key, strictly).

    Raises:
        FileNotFoundError: no finished pretraining for this config.
    """
    from safetensors.torch import load_file

    if load_pretrain_result(cfg, backbone) is None:
        raise FileNotFoundError(
            f"no pretrained {backbone} host for this config under {pretrain_dir(cfg, backbone)} (pretrain fingerprint "
            f"{cfg.pretrain_fingerprint()}); run_bench pretrains it first"
        )
    state = load_file(str(pretrain_dir(cfg, backbone) / PRETRAIN_WEIGHTS))
    model.load_state_dict(state, strict=True)


def pretrain_host(cfg: BenchConfig, backbone: str, log: Log = print) -> Dict[str, Any]:
    """Train the raw-input host of ``backbone`` for ``cfg.pretrain_steps`` and save its weights (safetensors) and
    ``pretrain.json`` (loss history, time, held-out loss) under ``pretrained/<backbone>/``.

    The stand-in for a released checkpoint: every variant of this encoder starts from these weights.
    """
    import torch
    from safetensors.torch import save_file

    torch.set_num_threads(int(cfg.threads))
    out = pretrain_dir(cfg, backbone)
    out.mkdir(parents=True, exist_ok=True)
    raw = get_variants(["raw" if backbone == "sonata" else "utonia_raw"])[0]
    root = data_dir_of(cfg)
    tokenizer = load_tokenizer(Path(cfg.out_dir))
    train_recs = split_records(root, "train", cfg.max_train_scenes)
    test_recs = split_records(root, "test", cfg.max_test_scenes)
    train_ds = make_dataset(raw, train_recs, tokenizer, cfg, "train")
    test_ds = make_dataset(raw, test_recs, tokenizer, cfg, "test")
    model = build_host(backbone, tokenizer, cfg, cfg.pretrain_seed)
    model.train()
    schedule = dataclasses.replace(cfg, steps=cfg.pretrain_steps, learning_rate=cfg.pretrain_learning_rate)
    collator = BenchCollator(tokenizer.pad_token_id, keep_code=False)
    log(f"[pretrain {backbone}] training the raw host {cfg.pretrain_steps} steps")
    train = train_model(model, train_ds, collator, schedule, cfg.pretrain_seed, out)
    nll = teacher_forced_nll(model, test_ds, test_recs, tokenizer, cfg, keep_code=False)
    nll_other = other_scene_nll(model, test_ds, test_recs, tokenizer, cfg, keep_code=False)
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(out / PRETRAIN_WEIGHTS))
    result = {"status": "ok", "backbone": backbone, "pretrain_fingerprint": cfg.pretrain_fingerprint(),
              "train": train, "held_out": nll, "held_out_other_scene_points": nll_other}
    write_json(out / PRETRAIN_RESULT, result)
    log(f"[pretrain {backbone}] done in {train['train_time_s']:.0f} s; held-out loss {_fmt(nll['nll_all'])} "
        f"(another scene's points: {_fmt(nll_other['nll_all'])})")
    return result


class OtherScenePoints:
    """A dataset view that pairs scene i's prompt and answer with scene i+1's point cloud: the held-out loss on
    it, against the real pairing, shows how much a model reads its point tokens (equal: not at all)."""

    def __init__(self, dataset) -> None:
        if len(dataset) < 2:
            raise ValueError(f"OtherScenePoints needs at least 2 scenes, got {len(dataset)}")
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        sample = dict(self.dataset[index])
        sample["point_clouds"] = self.dataset[(index + 1) % len(self.dataset)]["point_clouds"]
        return sample


def other_scene_nll(model, dataset, records: list, tokenizer, cfg: BenchConfig, keep_code: bool) -> Dict[str, Any]:
    """:func:`teacher_forced_nll` on :class:`OtherScenePoints` (every value None with fewer than 2 scenes)."""
    if len(dataset) < 2:
        return {f"nll_{k}": None for k in ("wall", "opening", "box", "all")}
    return teacher_forced_nll(model, OtherScenePoints(dataset), records, tokenizer, cfg, keep_code)


def _pretrain_worker(payload: Tuple[Dict[str, Any], str]) -> Dict[str, Any]:
    cfg_dict, backbone = payload
    cfg = BenchConfig.from_dict(cfg_dict)
    try:
        return pretrain_host(cfg, backbone)
    except Exception as exc:
        err = {"status": "error", "backbone": backbone, "error": f"{type(exc).__name__}: {exc}",
               "traceback": traceback.format_exc()}
        write_json(pretrain_dir(cfg, backbone) / "error.json", err)
        print(f"[pretrain {backbone}] FAILED: {err['error']}", flush=True)
        return err


def trainable_parameters(model) -> int:
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


# ============================================================================================== training
def _progress_callback_class():
    from transformers import TrainerCallback

    class _ProgressFile(TrainerCallback):
        """Append ``step / max_steps, loss, elapsed s`` to a text file at every log (to watch a long run)."""

        def __init__(self, path: Path) -> None:
            self.path = Path(path)
            self.t0 = time.perf_counter()

        def _write(self, text: str, mode: str) -> None:
            try:  # progress is a convenience: never let it stop a training run
                self.path.parent.mkdir(parents=True, exist_ok=True)
                with open(self.path, mode, encoding="utf-8") as fh:
                    fh.write(text)
            except OSError:
                pass

        def on_train_begin(self, args, state, control, **kwargs):
            self.t0 = time.perf_counter()
            self._write("", "w")
            return control

        def on_log(self, args, state, control, logs=None, **kwargs):
            if logs and "loss" in logs:
                self._write(f"step {state.global_step}/{state.max_steps} loss {float(logs['loss']):.4f} "
                            f"{time.perf_counter() - self.t0:.0f} s\n", "a")
            return control

    return _ProgressFile


def ProgressFile(path: Path):
    """A ``TrainerCallback`` writing the training progress to ``path`` (built lazily: transformers is imported late)."""
    return _progress_callback_class()(path)


def train_model(model, dataset, collator, cfg: BenchConfig, seed: int, work_dir: Path) -> Dict[str, Any]:
    """Train with the stock ``transformers.Trainer`` (AdamW, cosine schedule, the shared budget).

    Returns ``{"train_time_s", "steps", "loss_history": [(step, loss), ...], "final_loss"}``; ``final_loss`` is
    the mean logged loss over the last 10 % of steps.
    """
    from transformers import Trainer, TrainingArguments

    import spatiallm_rgbb

    callbacks = [ProgressFile(work_dir / "progress.txt")]
    if spatiallm_rgbb.is_wrapped(model):
        try:
            from ..train.callback import RGBBLoggingCallback

            callbacks.append(RGBBLoggingCallback())
        except Exception:  # the training helpers are optional here
            pass
    args = TrainingArguments(
        output_dir=str(work_dir / "trainer"),
        per_device_train_batch_size=cfg.batch_size,
        max_steps=cfg.steps,
        learning_rate=cfg.learning_rate,
        lr_scheduler_type="cosine",
        warmup_steps=cfg.warmup_steps,
        weight_decay=cfg.weight_decay,
        max_grad_norm=cfg.max_grad_norm,
        logging_steps=max(1, cfg.steps // 30),
        save_strategy="no",
        report_to="none",
        use_cpu=True,
        remove_unused_columns=False,
        seed=seed,
        data_seed=seed,
        disable_tqdm=True,
        dataloader_num_workers=0,
    )
    trainer = Trainer(model=model, args=args, train_dataset=dataset, data_collator=collator, callbacks=callbacks)
    from transformers.trainer_callback import PrinterCallback

    trainer.remove_callback(PrinterCallback)  # the loss history goes to result.json instead of stdout
    t0, c0 = time.perf_counter(), time.process_time()
    trainer.train()
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    history = []
    for row in trainer.state.log_history:
        if "loss" in row and "step" in row:
            entry = {"step": int(row["step"]), "loss": float(row["loss"])}
            for k in ("loss_ar", "loss_ratio", "loss_budget", "entropy"):
                if k in row:
                    entry[k] = float(row[k])
            history.append(entry)
    tail = [h["loss"] for h in history if h["step"] > 0.9 * cfg.steps] or [h["loss"] for h in history[-1:]]
    shutil.rmtree(work_dir / "trainer", ignore_errors=True)
    model.eval()
    return {
        "train_time_s": elapsed,
        "train_cpu_s": cpu,
        "steps": int(trainer.state.global_step),
        "loss_history": history,
        "final_loss": float(np.mean(tail)) if tail else None,
    }


# ============================================================================================== inference
def answer_token_count(dataset, index: int) -> int:
    sample = dataset[index]
    return int((sample["labels"] != -100).sum())


def default_max_new_tokens(datasets: Sequence, cfg: BenchConfig) -> int:
    """Longest target answer (tokens, end token included) over the datasets, + 25 % + 16."""
    if cfg.max_new_tokens is not None:
        return int(cfg.max_new_tokens)
    longest = max(answer_token_count(ds, i) for ds in datasets for i in range(len(ds)))
    return int(math.ceil(longest * 1.25)) + 16


def decode_to_layout(text: str, offset: np.ndarray, num_bins: int, source: str):
    """Generated text (bins, shifted frame) -> metric layout in the input frame, and (parsed, total) line counts."""
    from ..layout import Layout

    layout = Layout.from_text(text, source=source, warn=False)
    total = sum(1 for line in text.splitlines() if line.strip())
    parsed = len(layout.entities())
    layout.undiscretize(num_bins)
    layout.translate(np.asarray(offset, dtype=float))
    return layout, parsed, total


def generate_layouts(model, dataset, records: list, tokenizer, cfg: BenchConfig, out_dir: Path, keep_code: bool,
                     max_new_tokens: int, measure_prefill: bool = False) -> Dict[str, Any]:
    """Decode every scene greedily, one scene per ``generate`` call; write ``pred/<id>.txt`` (metric) and
    ``raw/<id>.txt`` (decoded text). Returns latency and parse statistics."""
    import torch

    pred_dir, raw_dir = out_dir / "pred", out_dir / "raw"
    pred_dir.mkdir(parents=True, exist_ok=True)
    raw_dir.mkdir(parents=True, exist_ok=True)
    model.eval()
    prompt_len = len(dataset.prompt_ids)
    times, prefill, new_tokens = [], [], []
    c0 = time.process_time()
    parsed_lines = total_lines = truncated = 0
    for i, rec in enumerate(records):
        sample = dataset[i]
        clouds = sample["point_clouds"][None]
        if not keep_code:
            clouds = clouds[..., :HOST_COLUMNS]
        ids = sample["input_ids"][None, :prompt_len]
        mask = torch.ones_like(ids)
        with torch.no_grad():
            if measure_prefill:
                t0 = time.perf_counter()
                model(input_ids=ids, attention_mask=mask, point_clouds=clouds)
                prefill.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            out = model.generate(input_ids=ids, attention_mask=mask, point_clouds=clouds, max_new_tokens=max_new_tokens,
                                 do_sample=False, eos_token_id=tokenizer.eos_token_id,
                                 pad_token_id=tokenizer.pad_token_id)
            times.append(time.perf_counter() - t0)
        gen = out[0, prompt_len:]
        new_tokens.append(int(gen.shape[0]))
        if gen.shape[0] >= max_new_tokens and int(gen[-1]) != tokenizer.eos_token_id:
            truncated += 1
        text = tokenizer.decode(gen, skip_special_tokens=True)
        loaded = rec.load()
        offset = np.asarray(loaded.points, dtype=np.float64).min(axis=0)
        layout, parsed, total = decode_to_layout(text, offset, cfg.num_bins, source=rec.scene_id)
        parsed_lines += parsed
        total_lines += total
        (raw_dir / f"{rec.scene_id}.txt").write_text(text, encoding="utf-8")
        (pred_dir / f"{rec.scene_id}.txt").write_text(layout.to_text() + "\n", encoding="utf-8")
    return {
        "latency_s": float(np.mean(times)) if times else None,
        "prefill_s": float(np.mean(prefill)) if prefill else None,
        "new_tokens_mean": float(np.mean(new_tokens)) if new_tokens else None,
        "truncated": int(truncated),
        "cpu_s": time.process_time() - c0,
        "valid_line_rate": parsed_lines / total_lines if total_lines else 0.0,
        "scenes": len(records),
    }


LINE_KINDS = (("wall", "wall_"), ("door", "door_"), ("window", "window_"), ("box", "bbox_"))


# which held-out loss a token of each line kind counts towards (besides "all")
_NLL_GROUPS = {"wall": ("wall",), "door": ("opening",), "window": ("opening",), "box": ("box",)}


def token_line_kinds(tokenizer, answer: str) -> Tuple[List[int], List[str]]:
    """Token ids of ``answer`` and, per token, the kind of layout line it belongs to (``wall``, ``door``,
    ``window``, ``box`` or ``other``); a line's newline belongs to that line."""
    enc = tokenizer(answer, add_special_tokens=False, return_offsets_mapping=True)
    line_kind = []
    for line in answer.split("\n"):
        kind = next((k for k, prefix in LINE_KINDS if line.startswith(prefix)), "other")
        line_kind += [kind] * (len(line) + 1)
    kinds = [line_kind[start] if start < len(line_kind) else "other" for start, _ in enc["offset_mapping"]]
    return list(enc["input_ids"]), kinds


def teacher_forced_nll(model, dataset, records: list, tokenizer, cfg: BenchConfig, keep_code: bool) -> Dict[str, Any]:
    """Held-out next-token loss (nats / token) of the ground-truth answers, split by the kind of layout line:
    ``nll_wall``, ``nll_opening`` (doors and windows), ``nll_box``, ``nll_all`` (every answer token, end included).

    A low-variance diagnostic beside the F1 of free decoding: it shows whether a variant's input makes the right
    answer more likely even where greedy decoding does not yet get the geometry within the IoU thresholds.
    """
    import torch
    import torch.nn.functional as F

    from ..data.dataset import training_layout_text

    sums: Dict[str, float] = {}
    counts: Dict[str, int] = {}
    model.eval()
    for i, rec in enumerate(records):
        sample = dataset[i]
        labels = sample["labels"]
        target = labels[labels != -100]
        loaded = rec.load()
        offset = np.asarray(loaded.points, dtype=np.float64).min(axis=0)
        ids, kinds = token_line_kinds(tokenizer, training_layout_text(loaded.layout, offset, cfg.num_bins))
        n_end = len(target) - len(ids)
        if n_end < 0 or target[: len(ids)].tolist() != ids:
            raise RuntimeError(f"scene {rec.scene_id}: re-tokenized answer does not match the dataset's labels")
        kinds = kinds + ["end"] * n_end
        clouds = sample["point_clouds"][None]
        if not keep_code:
            clouds = clouds[..., :HOST_COLUMNS]
        with torch.no_grad():
            logits = model(input_ids=sample["input_ids"][None], attention_mask=sample["attention_mask"][None],
                           point_clouds=clouds).logits[0]
        a = len(target)
        nll = F.cross_entropy(logits[-a - 1:-1].float(), target, reduction="none").tolist()
        for kind, value in zip(kinds, nll):
            for key in _NLL_GROUPS.get(kind, ()):
                sums[key] = sums.get(key, 0.0) + value
                counts[key] = counts.get(key, 0) + 1
            sums["all"] = sums.get("all", 0.0) + value
            counts["all"] = counts.get("all", 0) + 1
    return {f"nll_{k}": sums[k] / counts[k] if counts.get(k) else None for k in ("wall", "opening", "box", "all")}


def evaluate_predictions(meta_csv: Path, gt_dir: Path, pred_dir: Path) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """(flat summary, full ``evaluate`` result) of one prediction folder."""
    from ..eval import evaluate

    result = evaluate(str(meta_csv), str(gt_dir), str(pred_dir), verbose=False)
    return summary_metrics(result), result


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n", encoding="utf-8")
    os.replace(tmp, path)


# ============================================================================================== tasks
@dataclass(frozen=True)
class Task:
    variant: str
    seed: int


def plan_tasks(cfg: BenchConfig) -> List[Task]:
    """(variant, seed) pairs: multi-seed variants with every seed, the others with the first; the variants with
    controls first (they take longest)."""
    tasks = []
    for v in get_variants(cfg.variants):
        seeds = cfg.seeds if v.multi_seed else cfg.seeds[:1]
        tasks += [Task(v.name, s) for s in seeds]
    by_name = {v.name: v for v in get_variants(cfg.variants)}
    return sorted(tasks, key=lambda t: (not by_name[t.variant].controls, t.seed))


def task_dir(cfg: BenchConfig, task: Task) -> Path:
    return Path(cfg.out_dir) / "runs" / task.variant / f"seed{task.seed}"


def load_finished(cfg: BenchConfig, task: Task) -> Optional[Dict[str, Any]]:
    path = task_dir(cfg, task) / RESULT_FILE
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return data if data.get("fingerprint") == cfg.fingerprint() and data.get("status") == "ok" else None


def run_task(cfg: BenchConfig, task: Task, log: Log = print) -> Dict[str, Any]:
    """Train, decode and evaluate one (variant, seed); see the module docstring. Returns the result dict."""
    import torch

    torch.set_num_threads(int(cfg.threads))
    variant = get_variants([task.variant])[0]
    out = task_dir(cfg, task)
    out.mkdir(parents=True, exist_ok=True)
    root = data_dir_of(cfg)
    tokenizer = load_tokenizer(Path(cfg.out_dir))
    train_recs = split_records(root, "train", cfg.max_train_scenes)
    test_recs = split_records(root, "test", cfg.max_test_scenes)
    meta_csv = Path(cfg.out_dir) / "test_metadata.csv"
    gt_dir = root / "layout"

    train_ds = make_dataset(variant, train_recs, tokenizer, cfg, "train")
    test_ds = make_dataset(variant, test_recs, tokenizer, cfg, "test")
    t0 = time.perf_counter()
    for ds in (train_ds, test_ds):  # preprocess once (cached), outside the timed training
        for i in range(len(ds)):
            ds[i]
    prep_s = time.perf_counter() - t0
    max_new = default_max_new_tokens([train_ds, test_ds], cfg)

    model = build_variant_model(variant, tokenizer, cfg, task.seed)
    import spatiallm_rgbb

    params = {"trainable": trainable_parameters(model), "total": int(sum(p.numel() for p in model.parameters()))}
    if spatiallm_rgbb.is_wrapped(model):
        params["plugin"] = int(spatiallm_rgbb.count_plugin_parameters(model))
    elif hasattr(model, "naive_fusion"):
        params["plugin"] = int(sum(p.numel() for p in model.naive_fusion.parameters()))
    else:
        params["plugin"] = 0
    collator = BenchCollator(tokenizer.pad_token_id, keep_code=variant.uses_code)
    log(f"[{task.variant} seed {task.seed}] training {cfg.steps} steps ({params['trainable']:,} trainable parameters)")
    train = train_model(model, train_ds, collator, cfg, task.seed, out)
    log(f"[{task.variant} seed {task.seed}] trained in {train['train_time_s']:.0f} s, final loss {train['final_loss']:.3f}")

    conditions: Dict[str, Any] = {}
    cond_list: List[Tuple[str, Optional[Control]]] = [("base", None)]
    if variant.controls and cfg.run_controls and task.seed in cfg.seeds[: cfg.control_seeds]:
        cond_list += [(c.name, c) for c in default_controls(cfg.perturb_fraction, cfg.intensities)]
    for name, control in cond_list:
        ds = test_ds if control is None else make_dataset(variant, test_recs, tokenizer, cfg, "test", control)
        cdir = out / name
        gen = generate_layouts(model, ds, test_recs, tokenizer, cfg, cdir, variant.uses_code, max_new,
                               measure_prefill=control is None)
        summary, full = evaluate_predictions(meta_csv, gt_dir, cdir / "pred")
        summary["valid_line_rate"] = gen["valid_line_rate"]
        summary.update(teacher_forced_nll(model, ds, test_recs, tokenizer, cfg, variant.uses_code))
        if control is None:  # how much the model reads its point tokens at all (see OtherScenePoints)
            other = other_scene_nll(model, ds, test_recs, tokenizer, cfg, variant.uses_code)
            summary.update({f"{k}_other_scene": v for k, v in other.items()})
        write_json(cdir / "eval.json", full)
        conditions[name] = {"metrics": summary, "generation": gen,
                            "control": None if control is None else {"kind": control.kind, "value": control.value,
                                                                     "label": control.label}}
        log(f"[{task.variant} seed {task.seed}] {name}: layout F1@.25 {_fmt(summary['layout_f1@0.25'])} "
            f"box F1@.25 {_fmt(summary['box_f1@0.25'])} ({gen['latency_s']:.2f} s/scene, "
            f"{gen['truncated']} truncated)")
    result = {
        "status": "ok",
        "fingerprint": cfg.fingerprint(),
        "variant": task.variant,
        "seed": task.seed,
        "parameters": params,
        "train": train,
        "data_prep_s": prep_s,
        "max_new_tokens": max_new,
        "num_train_scenes": len(train_recs),
        "num_test_scenes": len(test_recs),
        "conditions": conditions,
    }
    write_json(out / RESULT_FILE, result)
    return result


def _fmt(v: Optional[float]) -> str:
    return "-" if v is None else f"{v:.3f}"


def _worker(payload: Tuple[Dict[str, Any], str, int]) -> Dict[str, Any]:
    cfg_dict, variant, seed = payload
    cfg = BenchConfig.from_dict(cfg_dict)
    task = Task(variant, seed)
    try:
        return run_task(cfg, task)
    except Exception as exc:  # reported, the other tasks go on
        err = {"status": "error", "variant": variant, "seed": seed, "error": f"{type(exc).__name__}: {exc}",
               "traceback": traceback.format_exc()}
        write_json(task_dir(cfg, task) / "error.json", err)
        print(f"[{variant} seed {seed}] FAILED: {err['error']}", flush=True)
        return err


# ============================================================================================== references
def quantization_ceiling(cfg: BenchConfig, root: Path, test_recs: list, meta_csv: Path) -> Dict[str, Any]:
    """Evaluate the ground truth itself after the round trip the models' answers go through (positive shift,
    discretization at ``num_bins``, back): the best score any variant can reach at this ``num_bins``."""
    from ..layout import Layout

    out = Path(cfg.out_dir) / "reference" / "gt_quantized" / "pred"
    out.mkdir(parents=True, exist_ok=True)
    for rec in test_recs:
        loaded = rec.load()
        offset = np.asarray(loaded.points, dtype=np.float64).min(axis=0)
        lay = loaded.layout.copy()
        lay.translate(-offset)
        lay.discretize(cfg.num_bins)
        lay.undiscretize(cfg.num_bins)
        lay.translate(offset)
        (out / f"{rec.scene_id}.txt").write_text(lay.to_text() + "\n", encoding="utf-8")
    summary, _ = evaluate_predictions(meta_csv, root / "layout", out)
    return summary


def machine_info() -> Dict[str, Any]:
    import torch
    import transformers

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "numpy": np.__version__,
    }


# ============================================================================================== driver
def run_bench(cfg: BenchConfig, log: Log = print, report: bool = True, command: Optional[str] = None) -> Dict[str, Any]:
    """Run every planned task (reusing finished ones), then write the report.

    Returns ``{"config", "machine", "tasks": [result, ...], "reference": {...}, "wall_time_s", "report": paths}``.
    """
    t_start = time.perf_counter()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    marker = out / "RUNNING.txt"
    marker.write_text(
        f"A benchmark run is writing this folder (pid {os.getpid()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}"
        f"{', command: ' + command if command else ''}).\nDo not delete its files while it runs; this note goes "
        "away when it finishes and results.md is written. Training progress: runs/<variant>/seed<k>/progress.txt\n",
        encoding="utf-8",
    )
    try:
        return _run_bench(cfg, log, report, command, t_start)
    finally:
        marker.unlink(missing_ok=True)


def run_workers(worker: Callable[[Any], Dict[str, Any]], payloads: Sequence[Any], jobs: int) -> List[Dict[str, Any]]:
    """``worker`` on every payload, in order: in this process for one job or payload, else in ``jobs`` spawned
    processes (one payload each, so every task starts from a fresh interpreter)."""
    if jobs > 1 and len(payloads) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(processes=min(jobs, len(payloads)), maxtasksperchild=1) as pool:
            return list(pool.imap(worker, payloads))
    return [worker(p) for p in payloads]


def _run_bench(cfg: BenchConfig, log: Log, report: bool, command: Optional[str], t_start: float) -> Dict[str, Any]:
    out = Path(cfg.out_dir)
    write_json(out / "bench_config.json", cfg.to_dict())
    root = prepare_data(cfg, log)
    prepare_tokenizer(out)
    test_recs = split_records(root, "test", cfg.max_test_scenes)
    train_recs = split_records(root, "train", cfg.max_train_scenes)
    meta_csv = write_split_metadata(root, [r.scene_id for r in test_recs], out / "test_metadata.csv")
    reference = {"gt_quantized": quantization_ceiling(cfg, root, test_recs, meta_csv)}
    log(f"data: {len(train_recs)} train / {len(test_recs)} test scenes in {root}; num_bins {cfg.num_bins}")

    pretrained: Dict[str, Any] = {}
    if cfg.pretrain_steps > 0:
        pending = []
        for backbone in needed_backbones(cfg):
            done = load_pretrain_result(cfg, backbone)
            if done is not None:
                pretrained[backbone] = done
                log(f"[pretrain {backbone}] reusing {pretrain_dir(cfg, backbone)}")
            else:
                pending.append(backbone)
        payloads = [(cfg.to_dict(), b) for b in pending]
        pretrained.update(zip(pending, run_workers(_pretrain_worker, payloads, cfg.jobs)))
        failed = [b for b, r in pretrained.items() if r.get("status") != "ok"]
        if failed:
            raise RuntimeError(f"pretraining failed for {failed}; see {Path(cfg.out_dir) / 'pretrained'}/<backbone>/error.json")

    tasks = plan_tasks(cfg)
    results: Dict[Task, Dict[str, Any]] = {}
    todo = []
    for t in tasks:
        done = load_finished(cfg, t)
        if done is not None:
            results[t] = done
            log(f"[{t.variant} seed {t.seed}] reusing {task_dir(cfg, t) / RESULT_FILE}")
        else:
            todo.append(t)
    log(f"{len(tasks)} tasks, {len(todo)} to run with {cfg.jobs} job(s) x {cfg.threads} thread(s)")
    payloads = [(cfg.to_dict(), t.variant, t.seed) for t in todo]
    results.update(zip(todo, run_workers(_worker, payloads, cfg.jobs)))

    bench = {
        "config": cfg.to_dict(),
        "fingerprint": cfg.fingerprint(),
        "machine": machine_info(),
        "tasks": [results[t] for t in tasks],
        "reference": reference,
        "pretrained": pretrained,
        "num_train_scenes": len(train_recs),
        "num_test_scenes": len(test_recs),
        "wall_time_s": time.perf_counter() - t_start,
        "command": command,
    }
    if report:
        from .report import write_report

        bench["report"] = write_report(bench, out)
    return bench


def rebuild_report(cfg: BenchConfig, command: Optional[str] = None) -> Dict[str, str]:
    """Rewrite the report from the finished tasks under ``cfg.out_dir`` (nothing is trained).

    Raises:
        FileNotFoundError: no finished task with this config's fingerprint.
    """
    from .report import write_report

    out = Path(cfg.out_dir)
    tasks = [r for r in (load_finished(cfg, t) for t in plan_tasks(cfg)) if r is not None]
    if not tasks:
        raise FileNotFoundError(f"no finished task under {out / 'runs'} matches this configuration "
                                f"(fingerprint {cfg.fingerprint()})")
    root = data_dir_of(cfg)
    test_recs = split_records(root, "test", cfg.max_test_scenes)
    meta_csv = write_split_metadata(root, [r.scene_id for r in test_recs], out / "test_metadata.csv")
    previous = {}
    if (out / "results.json").is_file():
        previous = json.loads((out / "results.json").read_text())
    bench = {
        "config": cfg.to_dict(),
        "fingerprint": cfg.fingerprint(),
        "machine": previous.get("machine") or machine_info(),
        "tasks": tasks,
        "reference": {"gt_quantized": quantization_ceiling(cfg, root, test_recs, meta_csv)},
        "pretrained": {b: r for b in needed_backbones(cfg) if (r := load_pretrain_result(cfg, b)) is not None}
        if cfg.pretrain_steps > 0 else {},
        "num_train_scenes": len(split_records(root, "train", cfg.max_train_scenes)),
        "num_test_scenes": len(test_recs),
        "wall_time_s": float(previous.get("wall_time_s") or 0.0),
        "command": previous.get("command") or command,
    }
    return write_report(bench, out)
