"""The ``run_bench`` driver: data -> prior floors -> pretrained hosts -> reading gate -> probe -> variant tasks ->
report. Each step lives in its own module (:mod:`.prepare`, :mod:`.floors`, :mod:`.train`, :mod:`.gate`,
:mod:`.probe`, :mod:`.tasks`, :mod:`.report`); everything finished is reused when the run is started again with the
same configuration, so an interrupted run continues where it stopped."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np
import torch
import transformers

from .config import BenchConfig
from .floors import prior_floors, quantization_ceiling
from .calibrate import load_calibration, run_calibration
from .gate import load_gate, run_gate
from .hosts import load_pretrain_result, needed_backbones, pretrain_dir
from .io import write_json, write_text
from .prepare import data_dir_of, prepare_data, prepare_tokenizer, split_records, write_split_metadata
from .probe import load_probe, run_probe
from .report import write_report
from .train import fmt
from .tasks import RESULT_FILE, Task, load_finished, plan_tasks, pretrain_worker, run_workers, task_dir, task_worker

Log = Callable[[str], None]
PROBE_TASK = "__probe__"


def machine_info() -> Dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "transformers": transformers.__version__,
            "numpy": np.__version__}


def run_bench(cfg: BenchConfig, log: Log = print, report: bool = True, command: Optional[str] = None) -> Dict[str, Any]:
    """Run every planned step (reusing finished ones), then write the report.

    Returns ``{"config", "machine", "tasks": [result, ...], "reference", "floors", "gate", "probe", "pretrained",
    "wall_time_s", "report": paths}``.
    """
    t_start = time.perf_counter()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    marker = out / "RUNNING.txt"
    write_text(marker, f"A benchmark run is writing this folder (pid {os.getpid()}, started "
               f"{time.strftime('%Y-%m-%d %H:%M:%S')}{', command: ' + command if command else ''}).\nDo not delete its "
               "files while it runs; this note goes away when it finishes and results.md is written. Training "
               "progress: runs/<variant>/seed<k>/progress.txt\n")
    try:
        return _run_bench(cfg, log, report, command, t_start)
    finally:
        marker.unlink(missing_ok=True)


def _pretrain_all(cfg: BenchConfig, log: Log) -> Dict[str, Any]:
    pretrained: Dict[str, Any] = {}
    if cfg.pretrain_steps <= 0:
        return pretrained
    pending = []
    for backbone in needed_backbones(cfg):
        done = load_pretrain_result(cfg, backbone)
        if done is not None:
            pretrained[backbone] = done
            log(f"[pretrain {backbone}] reusing {pretrain_dir(cfg, backbone)}")
        else:
            pending.append(backbone)
    payloads = [(cfg.to_dict(), b) for b in pending]
    pretrained.update(zip(pending, run_workers(pretrain_worker, payloads, cfg.jobs)))
    failed = [b for b, r in pretrained.items() if r.get("status") != "ok"]
    if failed:
        raise RuntimeError(f"pretraining failed for {failed}; see {Path(cfg.out_dir) / 'pretrained'}/<backbone>/error.json")
    return pretrained


def bench_worker(payload) -> Dict[str, Any]:
    """A variant task, or the probe (``variant == PROBE_TASK``), in a worker process."""
    cfg_dict, variant, _seed = payload
    if variant == PROBE_TASK:
        cfg = BenchConfig.from_dict(cfg_dict)
        torch.set_num_threads(int(cfg.threads))
        return {"status": "ok", "probe": run_probe(cfg)}
    return task_worker(payload)


def _run_tasks(cfg: BenchConfig, tasks: List[Task], with_probe: bool, log: Log):
    results: Dict[Task, Dict[str, Any]] = {}
    todo = []
    for t in tasks:
        done = load_finished(cfg, t)
        if done is not None:
            results[t] = done
            log(f"[{t.variant} seed {t.seed}] reusing {task_dir(cfg, t) / RESULT_FILE}")
        else:
            todo.append(t)
    log(f"{len(tasks)} tasks, {len(todo)} to run{' + the probe' if with_probe else ''} with {cfg.jobs} job(s) x "
        f"{cfg.threads} thread(s)")
    payloads = ([(cfg.to_dict(), PROBE_TASK, 0)] if with_probe else []) + [(cfg.to_dict(), t.variant, t.seed) for t in todo]
    got = run_workers(bench_worker, payloads, cfg.jobs)
    probe = None
    if with_probe:
        probe, got = got[0], got[1:]
        probe = probe.get("probe") if probe.get("status") == "ok" else {"error": probe.get("error")}
    results.update(zip(todo, got))
    return [results[t] for t in tasks], probe


def _run_bench(cfg: BenchConfig, log: Log, report: bool, command: Optional[str], t_start: float) -> Dict[str, Any]:
    out = Path(cfg.out_dir)
    torch.set_num_threads(int(cfg.threads))
    write_json(out / "bench_config.json", cfg.to_dict())
    root = prepare_data(cfg, log)
    prepare_tokenizer(out)
    test_recs = split_records(root, "test", cfg.max_test_scenes, cfg)
    train_recs = split_records(root, "train", cfg.max_train_scenes, cfg)
    meta_csv = write_split_metadata(root, [r.scene_id for r in test_recs], out / "test_metadata.csv")
    reference = {"gt_quantized": quantization_ceiling(cfg, test_recs, meta_csv)}
    log(f"data: {len(train_recs)} train / {len(test_recs)} test scenes in {root}; num_bins {cfg.num_bins}; "
        f"target {cfg.target}")
    floors = prior_floors(cfg, root, train_recs, test_recs, meta_csv, log)
    pretrained = _pretrain_all(cfg, log)
    tasks = plan_tasks(cfg)
    # the gate checks the host the variants start from: nothing to check without pretraining or variants
    gate = run_gate(cfg, pretrained, floors) if cfg.pretrain_steps > 0 or tasks else None
    if gate is not None:
        verdict = ("smoke run, not judged" if cfg.preset == "quick"
                   else "PASSED" if gate["passed"] else "FAILED")
        gap = "-" if gate["wall_gap"] is None else f"{gate['wall_gap']:.4f}"
        log(f"[gate] {verdict}: wall gap {gap}, extent corr {fmt(gate['extent_corr'])}, corrected wall F1 "
            f"{fmt(gate['wall_f1_corrected'])} vs constant {fmt(gate['constant_wall_f1_corrected'])}")
    calibration = None
    if cfg.calibrate:
        calibration = load_calibration(cfg) or run_calibration(cfg, log)
    skipped: List[str] = []
    if cfg.require_gate and gate is not None and not gate["passed"]:
        skipped = sorted({t.variant for t in tasks})
        tasks = []
        log("[gate] the raw host does not read its points: the LLM ablation is skipped (require_gate)")
    probe = load_probe(cfg) if cfg.probe else None
    results, new_probe = _run_tasks(cfg, tasks, cfg.probe and probe is None, log)
    probe = probe or new_probe
    bench = {
        "config": cfg.to_dict(), "fingerprint": cfg.fingerprint(), "machine": machine_info(), "tasks": results,
        "floors": floors, "gate": gate, "probe": probe, "calibration": calibration, "skipped_variants": skipped, "reference": reference,
        "pretrained": pretrained, "num_train_scenes": len(train_recs), "num_test_scenes": len(test_recs),
        "wall_time_s": time.perf_counter() - t_start, "command": command,
    }
    if report:
        bench["report"] = write_report(bench, out)
    return bench


def rebuild_report(cfg: BenchConfig, command: Optional[str] = None) -> Dict[str, str]:
    """Rewrite the report from the finished steps under ``cfg.out_dir`` (nothing is trained).

    Raises:
        FileNotFoundError: no finished task, gate or probe with this config.
    """
    out = Path(cfg.out_dir)
    tasks = [r for r in (load_finished(cfg, t) for t in plan_tasks(cfg)) if r is not None]
    gate = load_gate(cfg)
    probe = load_probe(cfg)
    calibration = load_calibration(cfg, partial=True)
    if not tasks and gate is None and probe is None and calibration is None:
        raise FileNotFoundError(f"no finished task, gate, probe or calibration under {out} matches this configuration "
                                f"(fingerprint {cfg.fingerprint()})")
    root = data_dir_of(cfg)
    test_recs = split_records(root, "test", cfg.max_test_scenes, cfg)
    train_recs = split_records(root, "train", cfg.max_train_scenes, cfg)
    meta_csv = write_split_metadata(root, [r.scene_id for r in test_recs], out / "test_metadata.csv")
    previous = json.loads((out / "results.json").read_text()) if (out / "results.json").is_file() else {}
    bench = {
        "config": cfg.to_dict(), "fingerprint": cfg.fingerprint(), "machine": previous.get("machine") or machine_info(),
        "tasks": tasks, "floors": prior_floors(cfg, root, train_recs, test_recs, meta_csv, log=lambda s: None),
        "gate": gate, "probe": probe, "calibration": calibration, "skipped_variants": previous.get("skipped_variants", []),
        "reference": {"gt_quantized": quantization_ceiling(cfg, test_recs, meta_csv)},
        "pretrained": {b: r for b in needed_backbones(cfg) if (r := load_pretrain_result(cfg, b)) is not None}
        if cfg.pretrain_steps > 0 else {},
        "num_train_scenes": len(train_recs), "num_test_scenes": len(test_recs),
        "wall_time_s": float(previous.get("wall_time_s") or 0.0), "command": previous.get("command") or command,
    }
    return write_report(bench, out)
