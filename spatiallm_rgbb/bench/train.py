"""Step 3 of the benchmark's data flow: training with the stock ``transformers.Trainer``, and the raw-input
pretraining of the shared host of each encoder (the stand-in for a released SpatialLM checkpoint)."""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Dict

import numpy as np
import torch
from safetensors.torch import save_file
from transformers import Trainer, TrainerCallback, TrainingArguments
from transformers.trainer_callback import PrinterCallback

from .. import is_wrapped
from ..train.callback import RGBBLoggingCallback
from .config import BenchConfig
from .evaluate import other_scene_nll, teacher_forced_nll
from .hosts import PRETRAIN_RESULT, PRETRAIN_WEIGHTS, build_host, pretrain_dir
from .io import write_json
from .prepare import BenchCollator, load_task_data
from .variants import get_variants

Log = Callable[[str], None]


class ProgressFile(TrainerCallback):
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


def _training_args(cfg: BenchConfig, seed: int, work_dir: Path) -> TrainingArguments:
    return TrainingArguments(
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


def train_model(model, dataset, collator, cfg: BenchConfig, seed: int, work_dir: Path) -> Dict[str, Any]:
    """Train with the stock ``transformers.Trainer`` (AdamW, cosine schedule, the shared budget).

    Returns ``{"train_time_s", "train_cpu_s", "steps", "loss_history": [{"step", "loss", ...}], "final_loss"}``;
    ``final_loss`` is the mean logged loss over the last 10 % of steps.
    """
    callbacks = [ProgressFile(work_dir / "progress.txt")]
    if is_wrapped(model):
        callbacks.append(RGBBLoggingCallback())
    trainer = Trainer(model=model, args=_training_args(cfg, seed, work_dir), train_dataset=dataset,
                      data_collator=collator, callbacks=callbacks)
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


def pretrain_host(cfg: BenchConfig, backbone: str, log: Log = print) -> Dict[str, Any]:
    """Train the raw-input host of ``backbone`` for ``cfg.pretrain_steps`` and save its weights (safetensors) and
    ``pretrain.json`` (loss history, time, held-out loss with its own and another scene's points) under
    ``pretrained/<backbone>/``. Every variant of this encoder starts from these weights."""
    torch.set_num_threads(int(cfg.threads))
    out = pretrain_dir(cfg, backbone)
    out.mkdir(parents=True, exist_ok=True)
    data = load_task_data(cfg, get_variants(["raw" if backbone == "sonata" else "utonia_raw"])[0], preload=False)
    tokenizer, train_ds, test_ds, test_recs = data.tokenizer, data.train_ds, data.test_ds, data.test_recs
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
    log(f"[pretrain {backbone}] done in {train['train_time_s']:.0f} s; held-out loss {fmt(nll['nll_all'])} "
        f"(another scene's points: {fmt(nll_other['nll_all'])})")
    return result


def fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"
