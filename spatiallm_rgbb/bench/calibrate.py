"""The calibration run: does door reading emerge during training, with the RGBB code and without it, and when?

One long training run of the door task (``cfg.target`` ``"arch"`` or ``"all"``) per arm (``cfg.calibration_variants``,
default ``raw`` and ``rgbb_noshift``: the code into the encoder stem only), every arm from the same seeded random host
(``cfg.pretrain_seed``; no pretraining: reading is what is being watched), the same data order, schedule
(``cfg.pretrain_learning_rate``, cosine, ``cfg.calibration_steps``) and budget. Every ``cfg.calibration_every`` steps
the test scenes are scored (RNG state saved and restored around it, so the training run is the one it would be
without the evaluations):

* ``nll_door`` / ``nll_door_other`` / ``door_gap``: teacher-forced door-line loss (nats / token) with the scene's own
  points, with another scene's, and their difference (0: the door lines do not depend on the points);
* ``wall_gap``: the same for the wall lines;
* ``wall_id_acc``: teacher-forced accuracy of the wall-id token(s) of every true door line (argmax given the true
  answer up to it), beside ``wall_id_prior_acc`` (always the most common id of the training doors);
* ``along_wall_err_m``: given the true answer up to and including the door's wall id, the greedily decoded door
  position's error along its true wall (metres), beside ``along_wall_mean_err_m`` (the training doors' mean
  position along their wall, as a fraction of its length);
* ``door_attention_ratio``: attention (mean over layers and heads) from the positions that predict door-line tokens
  to the point tokens holding door points, as a share of their attention to all point tokens, divided by those
  tokens' share of the point tokens (1: no preference for door tokens);
* ``door_f1``, ``corr_door_f1`` (and wall / window): SpatialLM-protocol F1@0.25 of full greedy decoding, official
  and corrected; ``extent_corr`` / ``extent_mae_m``: the decoded room extents against the truth (the reading
  gate's measure, :mod:`.gate`), so the raw arm's curve also says when the host starts to read its walls;
* ``door_count_acc`` / ``window_count_acc``: share of test scenes whose decoded answer has the true number of
  doors / windows, beside ``*_count_prior_acc`` (always the training scenes' most common count): a target that a
  reader which only averages its point tokens can still get.

Everything is written under ``calibration/<variant>/``: ``curve.json`` (one entry per evaluated step, appended as it
goes), the last Trainer checkpoint (``trainer/checkpoint-<step>``: an interrupted run resumes from it) and the
decoded layouts of each evaluation (``step<k>/pred``), ``progress.txt`` (step, loss, seconds: to watch a run).
``calibration.json`` gathers the arms.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import random
import re
import shutil
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from transformers import Trainer, TrainerCallback, TrainingArguments
from transformers.trainer_callback import PrinterCallback

from ..data.dataset import training_layout_text
from ..layout import Layout
from ..train.checkpoint import allow_numpy_rng_state
from .config import BenchConfig
from .decode import decode_to_layout, default_max_new_tokens, generate_layouts
from .evaluate import evaluate_predictions, extent_correlation, other_scene_nll, teacher_forced_nll
from .gate import decoded_extents
from .hosts import build_variant_model
from .io import write_json
from .prepare import HOST_COLUMNS, BenchCollator, gt_dir_of, load_task_data, scene_offset
from .probe import TokenCapture, voxel_targets
from .train import ProgressFile
from .variants import Variant, get_variants

CURVE_FILE = "curve.json"
RESULT_FILE = "calibration.json"
_DOOR_LINE = re.compile(r"^door_\d+=Door\(wall_(\d+),")
Log = Callable[[str], None]


# ============================================================================================== per-scene targets
@dataclasses.dataclass
class DoorLine:
    """One true door line of a test scene, located in the answer's tokens.

    ``id_tokens``: answer-token indices of the wall-id digits; ``comma_token``: index of the comma after them;
    ``line_tokens``: indices of every token of the line (its newline included); ``wall``: index of its wall in the
    layout; ``along_m`` / ``length_m``: the door centre's position along that wall from its start point and the
    wall's length (metres)."""

    id_tokens: List[int]
    comma_token: int
    line_tokens: List[int]
    wall: int
    along_m: float
    length_m: float


def _along(wall, x: float, y: float) -> Tuple[float, float]:
    d = np.array([wall.bx - wall.ax, wall.by - wall.ay], dtype=np.float64)
    length = float(np.linalg.norm(d))
    u = float(((x - wall.ax) * d[0] + (y - wall.ay) * d[1]) / max(length, 1e-9))
    return u, length


def door_lines(tokenizer, answer: str, layout: Layout) -> List[DoorLine]:
    """The door lines of ``answer`` (the training text of ``layout``), in order, with their token positions."""
    enc = tokenizer(answer, add_special_tokens=False, return_offsets_mapping=True)
    starts = [s for s, _ in enc["offset_mapping"]]
    out, pos, k = [], 0, 0
    for line in answer.split("\n"):
        m = _DOOR_LINE.match(line)
        if m:
            id_chars = range(pos + m.start(1), pos + m.end(1))
            ids = [i for i, s in enumerate(starts) if s in id_chars]
            comma = next(i for i, s in enumerate(starts) if s == pos + m.end(1))
            tokens = [i for i, s in enumerate(starts) if pos <= s <= pos + len(line)]
            door = layout.doors[k]
            wall = layout.wall_of(door)
            along, length = _along(wall, door.position_x, door.position_y)
            out.append(DoorLine(ids, comma, tokens, layout.walls.index(wall), along, length))
            k += 1
        pos += len(line) + 1
    return out


def training_door_priors(records: Sequence, cfg: BenchConfig) -> Dict[str, float]:
    """``{"wall_id": most common wall index of the training doors, "along_fraction": their mean position along
    the wall as a fraction of its length}``."""
    ids, fractions = [], []
    for rec in records:
        lay = rec.load().layout
        for door in lay.doors:
            wall = lay.wall_of(door)
            if wall is None:
                continue
            along, length = _along(wall, door.position_x, door.position_y)
            ids.append(lay.walls.index(wall))
            fractions.append(along / max(length, 1e-9))
    if not ids:
        raise ValueError("the calibration needs doors in the training scenes; none of them has one")
    values, counts = np.unique(ids, return_counts=True)
    return {"wall_id": int(values[np.argmax(counts)]), "along_fraction": float(np.mean(fractions)),
            "door_count": _mode([len(r.load().layout.doors) for r in records]),
            "window_count": _mode([len(r.load().layout.windows) for r in records])}


def _mode(values: Sequence[int]) -> int:
    found, counts = np.unique(np.asarray(values, dtype=np.int64), return_counts=True)
    return int(found[np.argmax(counts)])


def count_accuracy(pred_dir: Path, records: Sequence, priors: Mapping[str, int]) -> Dict[str, Optional[float]]:
    """Share of scenes whose decoded layout (``pred_dir/<id>.txt``) has the true number of doors / of windows,
    and the same for the training prior's count."""
    out: Dict[str, Optional[float]] = {}
    truth = [rec.load().layout for rec in records]
    preds = [Layout.from_file(str(Path(pred_dir) / f"{r.scene_id}.txt"), warn=False)
             if (Path(pred_dir) / f"{r.scene_id}.txt").is_file() else Layout() for r in records]
    for kind in ("door", "window"):
        true_n = [len(getattr(t, kind + "s")) for t in truth]
        out[f"{kind}_count_acc"] = float(np.mean([len(getattr(p, kind + "s")) == n for p, n in zip(preds, true_n)]))
        out[f"{kind}_count_prior_acc"] = float(np.mean([priors[f"{kind}_count"] == n for n in true_n]))
    return out


# ============================================================================================== measurements
@contextlib.contextmanager
def eager_attention(model):
    """Make the host's LLM compute attention weights (eager attention) for the duration; restored afterwards."""
    configs = {id(c): c for c in (model.config, getattr(getattr(model, "model", None), "config", None)) if c is not None}
    saved = [(c, c._attn_implementation) for c in configs.values()]
    for c, _ in saved:
        c._attn_implementation = "eager"
    try:
        yield
    finally:
        for c, value in saved:
            c._attn_implementation = value


def _clouds(sample: Mapping[str, Any], keep_code: bool) -> torch.Tensor:
    clouds = sample["point_clouds"][None]
    return clouds if keep_code else clouds[..., :HOST_COLUMNS]


def door_reading(model, dataset, records: Sequence, tokenizer, cfg: BenchConfig, keep_code: bool,
                 priors: Mapping[str, float]) -> Dict[str, Optional[float]]:
    """Wall-id accuracy, along-wall error and door attention ratio over the test scenes (module docstring)."""
    capture = TokenCapture(model)
    hits = prior_hits = 0
    errors, mean_errors, ratios = [], [], []
    prompt_len = len(dataset.prompt_ids)
    try:
        for i, rec in enumerate(records):
            loaded = rec.load()
            answer = training_layout_text(loaded.layout, scene_offset(loaded), cfg.num_bins)
            lines = door_lines(tokenizer, answer, loaded.layout)
            if not lines:
                continue
            sample = dataset[i]
            clouds = _clouds(sample, keep_code)
            labels = sample["labels"]
            a = int((labels != -100).sum())
            capture.reset()
            with torch.no_grad(), eager_attention(model):
                out = model(input_ids=sample["input_ids"][None], attention_mask=sample["attention_mask"][None],
                            point_clouds=clouds, output_attentions=True)
            logits = out.logits[0]
            n_seq = logits.shape[0]
            pred = logits[n_seq - a - 1:n_seq - 1].argmax(-1)
            target = labels[labels != -100]
            for line in lines:
                hits += int(all(int(pred[j]) == int(target[j]) for j in line.id_tokens))
                prior_hits += int(line.wall == priors["wall_id"])
            ratio = _door_attention_ratio(model, capture, out.attentions, clouds, loaded, cfg, n_seq, a,
                                          [j for line in lines for j in line.line_tokens])
            if ratio is not None:
                ratios.append(ratio)
            for line in lines:
                got = _decoded_along(model, tokenizer, sample, prompt_len, line, answer, loaded, cfg, clouds)
                truth = line.along_m
                mean_errors.append(abs(priors["along_fraction"] * line.length_m - truth))
                errors.append(abs(got - truth) if got is not None else line.length_m)
    finally:
        capture.remove()
    n = len(errors)
    return {"wall_id_acc": hits / n if n else None, "wall_id_prior_acc": prior_hits / n if n else None,
            "along_wall_err_m": float(np.mean(errors)) if n else None,
            "along_wall_mean_err_m": float(np.mean(mean_errors)) if n else None,
            "door_attention_ratio": float(np.mean(ratios)) if ratios else None, "doors": n}


def _door_attention_ratio(model, capture: TokenCapture, attentions, clouds: torch.Tensor, loaded, cfg: BenchConfig,
                          n_seq: int, a: int, door_tokens: Sequence[int]) -> Optional[float]:
    spans = getattr(model, "_point_spans", None)
    if not attentions or attentions[0] is None or not spans:
        raise RuntimeError("the host returned no attention weights (output_attentions under eager attention)")
    start, n_points = spans[0][0], spans[0][1]
    token_of_row = capture.token_of_row(int(clouds.shape[1])).cpu().numpy()
    voxel = voxel_targets(loaded, cfg)
    if len(voxel["door"]) != len(token_of_row):
        raise RuntimeError(f"scene {loaded.scene_id}: {len(voxel['door'])} voxel targets for {len(token_of_row)} rows")
    is_door = np.zeros(n_points, dtype=bool)
    is_door[token_of_row[voxel["door"]]] = True
    share = is_door.mean()
    if not is_door.any():
        return None
    attn = torch.stack([layer[0].float().mean(0) for layer in attentions]).mean(0)  # (n_seq, n_seq)
    queries = torch.tensor([n_seq - a - 1 + j for j in door_tokens])
    to_points = attn[queries, start + 1:start + 1 + n_points]
    frac = to_points[:, torch.from_numpy(is_door)].sum(1) / to_points.sum(1).clamp_min(1e-12)
    return float(frac.mean() / share)


def _decoded_along(model, tokenizer, sample, prompt_len: int, line: DoorLine, answer: str, loaded, cfg: BenchConfig,
                   clouds: torch.Tensor) -> Optional[float]:
    """The door position the model decodes given the true answer up to the comma after the wall id, as metres
    along the true wall; None when the completion does not parse."""
    ids = sample["input_ids"][None, :prompt_len + line.comma_token + 1]
    with torch.no_grad():
        out = model.generate(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=clouds, max_new_tokens=24,
                             do_sample=False, eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id)
    completion = tokenizer.decode(out[0, ids.shape[1]:], skip_special_tokens=True).split("\n")[0]
    prefix = tokenizer.decode(ids[0, prompt_len:], skip_special_tokens=True)
    door_line = prefix.split("\n")[-1] + completion
    walls = [ln for ln in answer.split("\n") if ln.startswith("wall_")]
    layout, parsed, _ = decode_to_layout("\n".join(walls + [door_line]), scene_offset(loaded), cfg.num_bins,
                                         source=loaded.scene_id)
    if parsed < len(walls) + 1 or not layout.doors:
        return None
    wall = loaded.layout.walls[line.wall]
    along, _ = _along(wall, layout.doors[0].position_x, layout.doors[0].position_y)
    return along


# ============================================================================================== one evaluation
@contextlib.contextmanager
def preserved_rng():
    """Save and restore the torch, numpy and Python RNG states (an evaluation must not change the training run)."""
    states = (torch.get_rng_state(), np.random.get_state(), random.getstate())
    try:
        yield
    finally:
        torch.set_rng_state(states[0])
        np.random.set_state(states[1])
        random.setstate(states[2])


def evaluate_step(model, variant: Variant, step: int, test_ds, test_recs, tokenizer, cfg: BenchConfig, out: Path,
                  priors: Mapping[str, float], max_new: int) -> Dict[str, Any]:
    """Every measurement of the module docstring at one training step (the model is left in eval mode)."""
    t0 = time.perf_counter()
    keep = variant.uses_code
    model.eval()
    own = teacher_forced_nll(model, test_ds, test_recs, tokenizer, cfg, keep_code=keep)
    other = other_scene_nll(model, test_ds, test_recs, tokenizer, cfg, keep_code=keep)
    entry: Dict[str, Any] = {"step": int(step)}
    for kind in ("door", "wall", "opening", "all"):
        a, b = own.get(f"nll_{kind}"), other.get(f"nll_{kind}")
        entry[f"nll_{kind}"], entry[f"nll_{kind}_other"] = a, b
        entry[f"{kind}_gap"] = None if a is None or b is None else b - a
    entry.update(door_reading(model, test_ds, test_recs, tokenizer, cfg, keep, priors))
    step_dir = out / f"step{step}"
    generate_layouts(model, test_ds, test_recs, tokenizer, cfg, step_dir, keep, max_new)
    summary, _ = evaluate_predictions(Path(cfg.out_dir) / "test_metadata.csv", gt_dir_of(cfg), step_dir / "pred")
    for key in ("wall_f1@0.25", "door_f1@0.25", "window_f1@0.25", "corr_wall_f1@0.25", "corr_door_f1@0.25",
                "corr_window_f1@0.25"):
        entry[key] = summary.get(key)
    ext = extent_correlation(decoded_extents(step_dir / "pred", test_recs))
    entry["extent_corr"], entry["extent_mae_m"] = ext["extent_corr"], ext["extent_mae_m"]
    entry.update(count_accuracy(step_dir / "pred", test_recs, priors))
    entry["eval_s"] = time.perf_counter() - t0
    return entry


class CalibrationCallback(TrainerCallback):
    """Evaluate every ``every`` steps (and at step 0 before training) and append to ``curve.json``."""

    def __init__(self, evaluate: Callable[[int], Dict[str, Any]], curve_path: Path, every: int, log: Log) -> None:
        self.evaluate, self.path, self.every, self.log = evaluate, Path(curve_path), int(every), log
        self.curve: List[Dict[str, Any]] = json.loads(self.path.read_text()) if self.path.is_file() else []

    def _run(self, step: int, model) -> None:
        if any(e["step"] == step for e in self.curve):
            return
        with preserved_rng():
            entry = self.evaluate(step)
        model.train()
        self.curve.append(entry)
        write_json(self.path, self.curve)
        self.log(f"[calibrate] step {step}: door gap {_fmt(entry['door_gap'])}, wall-id acc "
                 f"{_fmt(entry['wall_id_acc'])} (prior {_fmt(entry['wall_id_prior_acc'])}), along-wall error "
                 f"{_fmt(entry['along_wall_err_m'])} m (mean {_fmt(entry['along_wall_mean_err_m'])}), door attention "
                 f"x{_fmt(entry['door_attention_ratio'])}, door count acc {_fmt(entry['door_count_acc'])} (prior "
                 f"{_fmt(entry['door_count_prior_acc'])}), corrected door F1 {_fmt(entry['corr_door_f1@0.25'])}")

    def on_train_begin(self, args, state, control, model=None, **kwargs):
        if state.global_step == 0:
            self._run(0, model)
        return control

    def on_step_end(self, args, state, control, model=None, **kwargs):
        if state.global_step % self.every == 0:
            self._run(state.global_step, model)
        return control


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


# ============================================================================================== one arm
def calibration_dir(cfg: BenchConfig, variant: str) -> Path:
    return Path(cfg.out_dir) / "calibration" / variant


def _training_args(cfg: BenchConfig, work: Path) -> TrainingArguments:
    return TrainingArguments(
        output_dir=str(work / "trainer"), per_device_train_batch_size=cfg.batch_size, max_steps=cfg.calibration_steps,
        learning_rate=cfg.pretrain_learning_rate, lr_scheduler_type="cosine", warmup_steps=cfg.warmup_steps,
        weight_decay=cfg.weight_decay, max_grad_norm=cfg.max_grad_norm, logging_steps=max(1, cfg.calibration_every // 4),
        save_strategy="steps", save_steps=cfg.calibration_every, save_total_limit=1,
        report_to="none", use_cpu=True, remove_unused_columns=False, seed=cfg.pretrain_seed,
        data_seed=cfg.pretrain_seed, disable_tqdm=True, dataloader_num_workers=0,
    )


def _last_checkpoint(work: Path) -> Optional[str]:
    found = sorted((work / "trainer").glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
    return str(found[-1]) if found else None


def run_arm(cfg: BenchConfig, variant_name: str, log: Log = print) -> Dict[str, Any]:
    """Train one arm for ``cfg.calibration_steps`` with evaluations (module docstring); resumes from the last
    checkpoint of an interrupted run. Returns ``{"variant", "curve", "train_time_s", "fingerprint"}``."""
    torch.set_num_threads(int(cfg.threads))
    variant = get_variants([variant_name])[0]
    if variant.backbone != "sonata" or variant.fusion == "naive":
        raise ValueError(f"calibration variants must be Sonata-like point variants, got {variant_name!r}")
    work = calibration_dir(cfg, variant_name)
    work.mkdir(parents=True, exist_ok=True)
    done = work / RESULT_FILE
    if done.is_file():
        data = json.loads(done.read_text())
        if data.get("fingerprint") == cfg.calibration_fingerprint():
            return data
    stamp = work / "fingerprint.txt"
    if stamp.is_file() and stamp.read_text().strip() != cfg.calibration_fingerprint():
        shutil.rmtree(work)  # an unfinished run of another configuration
        work.mkdir(parents=True)
    stamp.write_text(cfg.calibration_fingerprint() + "\n")
    data = load_task_data(cfg, variant, preload=False)
    tokenizer, train_ds, test_ds, test_recs = data.tokenizer, data.train_ds, data.test_ds, data.test_recs
    priors = training_door_priors(data.train_recs, cfg)
    max_new = default_max_new_tokens([train_ds, test_ds], cfg)
    model = build_variant_model(variant, tokenizer, dataclasses.replace(cfg, pretrain_steps=0), cfg.pretrain_seed)
    callback = CalibrationCallback(
        lambda step: evaluate_step(model, variant, step, test_ds, test_recs, tokenizer, cfg, work, priors, max_new),
        work / CURVE_FILE, cfg.calibration_every, lambda s: log(f"[{variant_name}] {s}"))
    trainer = Trainer(model=model, args=_training_args(cfg, work), train_dataset=train_ds,
                      data_collator=BenchCollator(tokenizer.pad_token_id, keep_code=variant.uses_code),
                      callbacks=[callback, ProgressFile(work / "progress.txt")])
    trainer.remove_callback(PrinterCallback)
    t0 = time.perf_counter()
    resume = _last_checkpoint(work)
    if resume is not None:
        allow_numpy_rng_state()  # transformers 4.46 + torch >= 2.6 cannot read its own RNG-state file otherwise
    trainer.train(resume_from_checkpoint=resume)
    result = {"variant": variant_name, "label": variant.label, "curve": sorted(callback.curve, key=lambda e: e["step"]),
              "priors": priors, "train_time_s": time.perf_counter() - t0, "steps": cfg.calibration_steps,
              "fingerprint": cfg.calibration_fingerprint(),
              "loss_history": [{"step": int(r["step"]), "loss": float(r["loss"])}
                               for r in trainer.state.log_history if "loss" in r and "step" in r]}
    write_json(done, result)
    shutil.rmtree(work / "trainer", ignore_errors=True)
    return result


def calibration_worker(payload) -> Dict[str, Any]:
    """One arm in a worker process: ``(cfg dict, variant name)``."""
    cfg_dict, name = payload
    cfg = BenchConfig.from_dict(cfg_dict)
    return run_arm(cfg, name)


def run_calibration(cfg: BenchConfig, log: Log = print) -> Dict[str, Any]:
    """Every arm (in ``cfg.jobs`` processes); writes and returns ``calibration/calibration.json``:
    ``{"arms": {variant: result}, "steps", "every", "fingerprint"}``."""
    from .tasks import run_workers  # the worker pool lives with the tasks

    if cfg.target == "walls":
        raise ValueError("the calibration watches door reading: use --target arch or all, not walls")
    names = list(cfg.calibration_variants)
    results = run_workers(calibration_worker, [(cfg.to_dict(), n) for n in names], cfg.jobs)
    bench = {"arms": dict(zip(names, results)), "steps": cfg.calibration_steps, "every": cfg.calibration_every,
             "fingerprint": cfg.calibration_fingerprint()}
    write_json(Path(cfg.out_dir) / "calibration" / RESULT_FILE, bench)
    return bench


def load_calibration(cfg: BenchConfig, partial: bool = False) -> Optional[Dict[str, Any]]:
    """The finished calibration of this config, or None. With ``partial``, an unfinished one too: each arm's
    evaluations so far (``curve.json`` of a run of this config), marked ``"finished": False`` (what
    ``--report_only`` shows while a run goes on, or after it was stopped)."""
    path = Path(cfg.out_dir) / "calibration" / RESULT_FILE
    if path.is_file():
        data = json.loads(path.read_text())
        if data.get("fingerprint") == cfg.calibration_fingerprint():
            return data
    if not partial:
        return None
    arms: Dict[str, Any] = {}
    for name in cfg.calibration_variants:
        work = calibration_dir(cfg, name)
        stamp, curve = work / "fingerprint.txt", work / CURVE_FILE
        if (work / RESULT_FILE).is_file():
            done = json.loads((work / RESULT_FILE).read_text())
            if done.get("fingerprint") == cfg.calibration_fingerprint():
                arms[name] = {**done, "finished": True}
                continue
        if stamp.is_file() and stamp.read_text().strip() == cfg.calibration_fingerprint() and curve.is_file():
            variant = get_variants([name])[0]
            arms[name] = {"variant": name, "label": variant.label, "finished": False, "steps": cfg.calibration_steps,
                          "curve": sorted(json.loads(curve.read_text()), key=lambda e: e["step"])}
    if not arms:
        return None
    return {"arms": arms, "steps": cfg.calibration_steps, "every": cfg.calibration_every,
            "fingerprint": cfg.calibration_fingerprint(), "finished": False}
