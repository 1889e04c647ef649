"""Benchmark tasks: one task is (variant, seed): build the host (seeded, from the pretrained weights), wrap it or
attach the naive fusion, train it, decode every test scene, evaluate; for variants with controls the same trained
model is decoded again under each inference-only control. A task writes ``runs/<variant>/seed<k>/``:
``result.json`` (summary, timings, parameters, loss history), ``<condition>/pred/*.txt``, ``<condition>/raw/*.txt``
(the decoded text) and ``<condition>/eval.json``. Finished tasks whose config fingerprint matches are reused, so an
interrupted run continues where it stopped. Tasks run in spawned worker processes (:func:`run_workers`)."""

from __future__ import annotations

import json
import multiprocessing as mp
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import torch

from .config import BenchConfig
from .decode import default_max_new_tokens, generate_layouts
from .evaluate import evaluate_predictions, other_scene_nll, teacher_forced_nll
from .hosts import build_variant_model, parameter_counts, pretrain_dir
from .io import write_json
from .prepare import BenchCollator, TaskData, load_task_data, make_dataset
from .train import fmt, pretrain_host, train_model
from .variants import Control, Variant, default_controls, get_variants

RESULT_FILE = "result.json"
Log = Callable[[str], None]


@dataclass(frozen=True)
class Task:
    variant: str
    seed: int


def plan_tasks(cfg: BenchConfig) -> List[Task]:
    """(variant, seed) pairs: multi-seed variants with every seed, the others with the first; the variants with
    controls first (they take longest)."""
    tasks = []
    variants = get_variants(cfg.variants)
    for v in variants:
        seeds = cfg.seeds if v.multi_seed else cfg.seeds[:1]
        tasks += [Task(v.name, s) for s in seeds]
    by_name = {v.name: v for v in variants}
    return sorted(tasks, key=lambda t: (not by_name[t.variant].controls, t.seed))


def task_dir(cfg: BenchConfig, task: Task) -> Path:
    return Path(cfg.out_dir) / "runs" / task.variant / f"seed{task.seed}"


def load_finished(cfg: BenchConfig, task: Task) -> Optional[Dict[str, Any]]:
    path = task_dir(cfg, task) / RESULT_FILE
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return data if data.get("fingerprint") == cfg.fingerprint() and data.get("status") == "ok" else None


def evaluate_condition(model, variant: Variant, data: TaskData, cfg: BenchConfig, out: Path, name: str,
                       control: Optional[Control], max_new: int) -> Dict[str, Any]:
    """Decode and score one condition (the plain evaluation or an inference-only control) of a trained model."""
    ds = data.test_ds if control is None else make_dataset(variant, data.test_recs, data.tokenizer, cfg, "test", control)
    cdir = out / name
    gen = generate_layouts(model, ds, data.test_recs, data.tokenizer, cfg, cdir, variant.uses_code, max_new,
                           measure_prefill=control is None)
    summary, full = evaluate_predictions(data.meta_csv, data.gt_dir, cdir / "pred")
    summary["valid_line_rate"] = gen["valid_line_rate"]
    summary.update(teacher_forced_nll(model, ds, data.test_recs, data.tokenizer, cfg, variant.uses_code))
    if control is None:  # how much the model reads its point tokens at all (see OtherScenePoints)
        other = other_scene_nll(model, ds, data.test_recs, data.tokenizer, cfg, variant.uses_code)
        summary.update({f"{k}_other_scene": v for k, v in other.items()})
    write_json(cdir / "eval.json", full)
    return {"metrics": summary, "generation": gen,
            "control": None if control is None else {"kind": control.kind, "value": control.value, "label": control.label}}


def run_task(cfg: BenchConfig, task: Task, log: Log = print) -> Dict[str, Any]:
    """Train, decode and evaluate one (variant, seed); see the module docstring. Returns the result dict."""
    torch.set_num_threads(int(cfg.threads))
    variant = get_variants([task.variant])[0]
    out = task_dir(cfg, task)
    out.mkdir(parents=True, exist_ok=True)
    data = load_task_data(cfg, variant)
    max_new = default_max_new_tokens([data.train_ds, data.test_ds], cfg)
    model = build_variant_model(variant, data.tokenizer, cfg, task.seed)
    params = parameter_counts(model)
    collator = BenchCollator(data.tokenizer.pad_token_id, keep_code=variant.uses_code)
    tag = f"[{task.variant} seed {task.seed}]"
    log(f"{tag} training {cfg.steps} steps ({params['trainable']:,} trainable parameters)")
    train = train_model(model, data.train_ds, collator, cfg, task.seed, out)
    log(f"{tag} trained in {train['train_time_s']:.0f} s, final loss {train['final_loss']:.3f}")
    cond_list: List[Tuple[str, Optional[Control]]] = [("base", None)]
    if variant.controls and cfg.run_controls and task.seed in cfg.seeds[: cfg.control_seeds]:
        cond_list += [(c.name, c) for c in default_controls(cfg.perturb_fraction, cfg.intensities)]
    conditions: Dict[str, Any] = {}
    for name, control in cond_list:
        conditions[name] = entry = evaluate_condition(model, variant, data, cfg, out, name, control, max_new)
        s, gen = entry["metrics"], entry["generation"]
        log(f"{tag} {name}: wall F1c@.25 {fmt(s.get('corr_wall_f1@0.25'))} door F1c@.25 "
            f"{fmt(s.get('corr_door_f1@0.25'))} ({gen['latency_s']:.2f} s/scene, {gen['truncated']} truncated)")
    result = {
        "status": "ok", "fingerprint": cfg.fingerprint(), "variant": task.variant, "seed": task.seed,
        "parameters": params, "train": train, "data_prep_s": data.prep_s, "max_new_tokens": max_new,
        "num_train_scenes": len(data.train_recs), "num_test_scenes": len(data.test_recs), "conditions": conditions,
    }
    write_json(out / RESULT_FILE, result)
    return result


def _error(exc: Exception, **where: Any) -> Dict[str, Any]:
    return {"status": "error", **where, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}


def task_worker(payload: Tuple[Dict[str, Any], str, int]) -> Dict[str, Any]:
    """Worker entry of one task (errors are reported in ``error.json``; the other tasks go on)."""
    cfg_dict, variant, seed = payload
    cfg = BenchConfig.from_dict(cfg_dict)
    task = Task(variant, seed)
    try:
        return run_task(cfg, task)
    except Exception as exc:
        err = _error(exc, variant=variant, seed=seed)
        write_json(task_dir(cfg, task) / "error.json", err)
        print(f"[{variant} seed {seed}] FAILED: {err['error']}", flush=True)
        return err


def pretrain_worker(payload: Tuple[Dict[str, Any], str]) -> Dict[str, Any]:
    """Worker entry of one pretraining."""
    cfg_dict, backbone = payload
    cfg = BenchConfig.from_dict(cfg_dict)
    try:
        return pretrain_host(cfg, backbone)
    except Exception as exc:
        err = _error(exc, backbone=backbone)
        write_json(pretrain_dir(cfg, backbone) / "error.json", err)
        print(f"[pretrain {backbone}] FAILED: {err['error']}", flush=True)
        return err


def run_workers(worker: Callable[[Any], Dict[str, Any]], payloads: Sequence[Any], jobs: int) -> List[Dict[str, Any]]:
    """``worker`` on every payload, in order: in this process for one job or payload, else in ``jobs`` spawned
    processes (one payload each, so every task starts from a fresh interpreter)."""
    if jobs > 1 and len(payloads) > 1:
        with mp.get_context("spawn").Pool(processes=min(jobs, len(payloads)), maxtasksperchild=1) as pool:
            return list(pool.imap(worker, payloads))
    return [worker(p) for p in payloads]
