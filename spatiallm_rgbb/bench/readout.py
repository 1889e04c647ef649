"""Tier 1, the interface read-out: do the point tokens carry the layout, without an LLM?

For each variant of :data:`READOUT_VARIANTS` and seed, the seeded host's point encoder (identical weights per seed
across variants; + the plugin for the wrapped variants) and a :class:`~.readout_head.ReadoutHead` (learned queries,
attention pooling over the tokens, set matching) are trained together for ``cfg.readout_steps`` steps, one training
scene per step, on the tokens the projector would read (after the shift hook for ``full`` / ``random_code``).
Optimiser: AdamW, the encoder and the head at ``cfg.readout_learning_rate`` and the plugin's parameters in the
plugin's own group (:func:`spatiallm_rgbb.train.optim.rgbb_parameter_groups`, as a user builds it), linear warm-up
then cosine decay to 10 %, gradient norm clipped at 1. The wrapped variants with the shift add the plugin's ratio /
budget / entropy terms (the method's loss with the read-out's loss in place of ``L_AR``). Augmentation (with
``cfg.readout_augment``): a random number of quarter turns about z and a random translation of up to 1 m (whole
voxels) of the input rows and targets, every step.

Variants (the bench's own, :mod:`.variants`): ``raw`` (SpatialLM's 9 columns, host not wrapped),
``rgbb_noshift`` (the code columns into the stem), ``full`` (code + routed shift), ``random_code`` (``full`` on a
per-scene random permutation of the groups).

The head's sets are decoded (:func:`~.readout_head.decode_sets`) into a metric layout, written as SpatialLM layout
text (bins, shifted frame: the answer an LLM host would write), decoded back exactly as a model's text is
(:func:`~.decode.decode_to_layout`) and scored with the project's eval (official and corrected protocol) on the
``arch`` ground truth (walls, doors, windows), beside the prior floors (:mod:`.floors`) and the quantization
ceiling. Every (variant, seed) is cached in ``<out>/readout/runs/`` and reused while the read-out fingerprint
matches, so an interrupted run resumes with the runs still missing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from .. import RGBBConfig, get_plugin, is_wrapped, wrap
from ..data.dataset import training_layout_text
from ..layout.entities import grid_size
from ..method import regularized_loss, regularizer_terms
from .config import BenchConfig
from .decode import decode_to_layout
from .evaluate import evaluate_predictions
from .hosts import build_host
from .io import write_json, write_text
from .probe import TokenCapture, auc_score, true_and_random_rows, voxel_targets
from .readout_head import (
    ReadoutHead, SceneTargets, decode_output, layout_targets, rotate_targets, set_loss, translate_targets,
)
from .stats import _stats, compare
from .variants import get_variants

READOUT_VARIANTS = ("raw", "rgbb_noshift", "full", "random_code")
# the columns of the read-out table (official, then corrected)
READOUT_METRICS: Tuple[Tuple[str, str], ...] = tuple(
    (f"{p}{k}", f"{lab}{' (corr.)' if p else ''}")
    for p in ("", "corr_")
    for k, lab in (("wall_f1@0.25", "Wall F1@.25"), ("wall_f1@0.5", "Wall F1@.5"), ("door_f1@0.25", "Door F1@.25"),
                   ("door_f1@0.5", "Door F1@.5"), ("window_f1@0.25", "Win F1@.25"), ("window_f1@0.5", "Win F1@.5"),
                   ("layout_miss@0.25", "Layout Miss@.25"), ("opening_miss@0.25", "Opening Miss@.25"))
)
LOWER_BETTER = {"layout_miss@0.25", "opening_miss@0.25", "corr_layout_miss@0.25", "corr_opening_miss@0.25"}
# (a, b, what): the comparisons of the honesty checks
READOUT_COMPARISONS = (
    ("rgbb_noshift", "raw", "RGBB code columns vs raw input"),
    ("full", "raw", "full interface vs raw input"),
    ("full", "rgbb_noshift", "routed shift on top of the code columns"),
    ("full", "random_code", "semantic code vs random four-colour code"),
    ("random_code", "raw", "random code vs raw input"),
)
HONESTY_METRICS = ("corr_wall_f1@0.25", "corr_door_f1@0.25", "corr_window_f1@0.25", "corr_door_f1@0.5",
                   "corr_window_f1@0.5", "corr_opening_miss@0.25", "door_f1@0.25", "window_f1@0.25",
                   "token_auc_door", "token_auc_window")
READOUT_VERSION = 2  # bump when the head, its loss, decoding or the training loop change (invalidates cached runs)
WARMUP_STEPS = 30
PARTS = ("wall_exist", "wall_l1", "open_cls", "open_l1", "token")
MAX_SHIFT_M = 1.0
Log = Callable[[str], None]


# ============================================================================================== config
def readout_config(cfg: BenchConfig) -> BenchConfig:
    """The config the read-out runs with: ``cfg`` with the ``arch`` target (walls, doors, windows), the read-out's
    seeds as the floors' seeds and its test-scene count as ``max_test_scenes`` (so the floors see the same scenes)."""
    return dataclasses.replace(cfg, target="arch", seeds=tuple(cfg.readout_seeds),
                               max_test_scenes=cfg.readout_test_scenes, max_train_scenes=cfg.readout_train_scenes)


READOUT_FIELDS = ("data_dir", "n_scenes", "data_seed", "scene_preset", "scene_overrides", "split", "num_bins",
                  "llm_overrides", "point_overrides", "base_rgbb", "readout_steps", "readout_learning_rate",
                  "readout_train_scenes", "readout_test_scenes", "readout_augment")


def readout_fingerprint(cfg: BenchConfig, device: str = "cpu", variant: Optional[str] = None) -> str:
    """A hash of what changes a read-out run: data, host, the read-out's budget, the device kind and, unless
    ``variant`` is ``raw`` (not wrapped), the package's plugin defaults (a new default start / learning rate of the
    code columns invalidates the wrapped variants' runs)."""
    d = {k: getattr(cfg, k) for k in READOUT_FIELDS}
    d["version"] = READOUT_VERSION
    if variant != "raw":
        d["rgbb_defaults"] = RGBBConfig().to_dict()
    d["device"] = torch.device(device).type
    return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]


# ============================================================================================== scenes
def readout_scenes(records: Sequence, cfg: BenchConfig, split: str) -> List[Dict[str, Any]]:
    """Per scene: host rows with the true code (``rows``) and with the random code (``rows_random``), the set
    targets in the shifted frame, the positive shift (``offset``) and the mean wall thickness."""
    from .prepare import random_code_control

    control = random_code_control(split)
    out = []
    for index, rec in enumerate(records):
        loaded = rec.load()
        pre, rnd = true_and_random_rows(loaded, cfg, control, index)
        offset = np.asarray(pre.offset, dtype=np.float64)
        shifted = loaded.layout.copy()
        shifted.translate(-offset)
        voxel = voxel_targets(loaded, cfg)
        out.append({"id": rec.scene_id, "rows": torch.as_tensor(pre.point_cloud, dtype=torch.float32),
                    "row_labels": torch.as_tensor(np.stack([voxel["door"], voxel["window"]], axis=1)),
                    "rows_random": torch.as_tensor(rnd.point_cloud, dtype=torch.float32),
                    "targets": layout_targets(shifted), "offset": offset,
                    "thickness": [float(w.thickness) for w in loaded.layout.walls]})
    return out


def augment_rows(rows: torch.Tensor, targets: SceneTargets, rng: np.random.Generator, num_bins: int,
                 max_shift_m: float = MAX_SHIFT_M) -> Tuple[torch.Tensor, SceneTargets]:
    """A random number of quarter turns about z (each ``(x, y) -> (y_max - y, x)`` on the xyz columns and the grid,
    so the frame stays positive) and a random translation by whole voxels (up to ``max_shift_m``), applied to the
    rows ``[grid(3), xyz(3), ...]`` and to the targets alike."""
    rows = rows.clone()
    g, xyz = rows[:, 0:3], rows[:, 3:6]
    for _ in range(int(rng.integers(4))):
        g_y, y_max = g[:, 1].max(), float(xyz[:, 1].max())
        gx, gy = g[:, 0].clone(), g[:, 1].clone()
        g[:, 0], g[:, 1] = g_y - gy, gx
        x, y = xyz[:, 0].clone(), xyz[:, 1].clone()
        xyz[:, 0], xyz[:, 1] = y_max - y, x
        targets = rotate_targets(targets, 1, y_max, 0.0)
    gs = grid_size(num_bins)
    steps = rng.integers(0, int(max_shift_m / gs) + 1, size=2)
    room = num_bins - 1 - g[:, :2].max(dim=0).values.numpy()
    steps = np.minimum(steps, np.maximum(room, 0)).astype(np.int64)
    g[:, 0] += float(steps[0])
    g[:, 1] += float(steps[1])
    xyz[:, 0] += float(steps[0] * gs)
    xyz[:, 1] += float(steps[1] * gs)
    return rows, translate_targets(targets, float(steps[0] * gs), float(steps[1] * gs))


# ============================================================================================== the model


def encode(model, capture: TokenCapture, rows: torch.Tensor, device: torch.device) -> Tuple[torch.Tensor, torch.Tensor]:
    """The scene's point tokens (the projector's input), each token's position (the mean xyz of its rows) and
    each row's token."""
    capture.reset()
    if is_wrapped(model):
        get_plugin(model).state.scene_stats.clear()
    rows = rows.to(device)
    model.forward_point_cloud(rows, device, torch.float32)
    tokens = capture.tokens
    index = capture.token_of_row(rows.shape[0])
    n = tokens.shape[0]
    sums = torch.zeros(n, 3, device=device).index_add_(0, index, rows[:, 3:6].float())
    counts = torch.zeros(n, device=device).index_add_(0, index, torch.ones(len(index), device=device))
    return tokens, sums / counts.clamp_min(1.0)[:, None], index


def token_targets(index: torch.Tensor, n_tokens: int, row_labels: torch.Tensor) -> torch.Tensor:
    """(n_tokens, 2) door / window per token: any of its rows (the probe's rule)."""
    out = torch.zeros(n_tokens, row_labels.shape[1], device=index.device)
    return out.index_add_(0, index, row_labels.to(index.device).float()).clamp_(max=1.0)


def readout_model(variant_name: str, tokenizer, cfg: BenchConfig, seed: int):
    """The seeded host of ``variant_name`` (identical host weights per seed across variants), wrapped as the bench
    wraps it (the shared base config + the variant's overrides, plugin init seeded)."""
    (variant,) = get_variants([variant_name])
    model = build_host("sonata", tokenizer, cfg, seed)
    torch.manual_seed(seed + 200_003)
    if variant.fusion == "point":
        base = RGBBConfig.from_dict({**RGBBConfig().to_dict(), **cfg.base_rgbb})
        wrap(model, variant.rgbb_config(base))
    elif variant.fusion != "none":
        raise ValueError(f"the read-out runs the point-fusion variants and raw, not {variant_name!r}")
    return model, variant


def optimizer_groups(model, head: torch.nn.Module, lr: float) -> List[Dict[str, Any]]:
    """AdamW groups: the encoder at ``lr``, the plugin's parameters in the plugin's own group (the package's
    optimizer-group helper, as a user builds it), the head at ``lr``. Only the encoder, plugin and head train."""
    enc = [p for p in model.point_backbone.parameters() if p.requires_grad]
    groups: List[Dict[str, Any]] = []
    if is_wrapped(model):
        plugin = [p for p in get_plugin(model).parameters() if p.requires_grad]
        keep = {id(p) for p in enc + plugin}
        try:
            from ..train.optim import rgbb_parameter_groups
        except ImportError:  # before the helper exists: one group, the plugin at the host's lr
            rgbb_parameter_groups = None
        if rgbb_parameter_groups is not None:
            for g in rgbb_parameter_groups(model, lr, 0.0):
                params = [p for p in g["params"] if id(p) in keep]
                if params:
                    groups.append({**g, "params": params})
        else:
            groups = [{"params": enc, "lr": lr}, {"params": plugin, "lr": lr}]
    else:
        groups = [{"params": enc, "lr": lr}]
    groups.append({"params": list(head.parameters()), "lr": lr})
    for g in groups:
        g.setdefault("lr", lr)
        g["weight_decay"] = 0.0
    return groups


def _lr_factor(step: int, total: int) -> float:
    if step < WARMUP_STEPS:
        return (step + 1) / WARMUP_STEPS
    frac = (step - WARMUP_STEPS) / max(1, total - WARMUP_STEPS)
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(frac, 1.0)))


def _autocast(device: torch.device):
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast("cpu", enabled=False)


def code_usage(model) -> Optional[Dict[str, float]]:
    """The code columns' weight norm (``code_stem_norm``; None for an unwrapped host)."""
    if not is_wrapped(model):
        return None
    stem = get_plugin(model).code_stem
    return {"code_stem_norm": float(stem.weight.detach().float().norm())}


def train_readout(variant_name: str, seed: int, train: Sequence, test: Sequence, tokenizer, cfg: BenchConfig,
                  device: str = "cpu", log: Log = print) -> Dict[str, Any]:
    """Train encoder (+ plugin) + read-out head for one (variant, seed); the decoded test answers (SpatialLM
    layout text, bins, shifted frame) and the training record."""
    dev = torch.device(device)
    torch.set_num_threads(int(cfg.threads))
    model, variant = readout_model(variant_name, tokenizer, cfg, seed)
    model.to(dev)
    for p in model.parameters():
        p.requires_grad_(False)
    for p in model.point_backbone.parameters():
        p.requires_grad_(True)
    if is_wrapped(model):
        get_plugin(model).set_trainable(True)
    capture = TokenCapture(model)
    width = model.point_proj.in_features if hasattr(model.point_proj, "in_features") else model.point_proj[0].in_features
    heights = [h for s in train for h in s["targets"].walls[:, 5]]
    torch.manual_seed(seed + 300_007)
    head = ReadoutHead(width, wall_height=float(np.mean(heights)) if heights else 2.8).to(dev)
    opt = torch.optim.AdamW(optimizer_groups(model, head, float(cfg.readout_learning_rate)))
    steps = int(cfg.readout_steps)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, steps))
    params = [p for g in opt.param_groups for p in g["params"]]
    rate = np.mean(np.concatenate([s["row_labels"].numpy() for s in train]), axis=0) if train else np.ones(2)
    pos_weight = torch.as_tensor(np.clip((1 - rate) / np.maximum(rate, 1e-4), 1.0, 100.0), dtype=torch.float32)
    rng = np.random.default_rng([int(seed), 9_101])
    order = np.concatenate([rng.permutation(len(train)) for _ in range(steps // max(1, len(train)) + 1)])
    plugin_cfg = get_plugin(model).config if is_wrapped(model) else None
    shift = plugin_cfg is not None and plugin_cfg.use_shift
    keep_code = variant.uses_code
    rows_key = "rows_random" if variant.code == "random" else "rows"
    model.train()
    head.train()
    t0 = time.perf_counter()
    curve, window = [], []
    for step in range(steps):
        scene = train[int(order[step])]
        rows = scene[rows_key] if keep_code else scene["rows"][:, :9]
        targets = scene["targets"]
        if cfg.readout_augment:
            rows, targets = augment_rows(rows, targets, rng, cfg.num_bins)
        with _autocast(dev):
            tokens, coords, index = encode(model, capture, rows, dev)
            out = head(tokens, coords)
        labels = token_targets(index, tokens.shape[0], scene["row_labels"])
        loss, parts = set_loss(out, targets, labels, pos_weight)
        if shift:
            terms = regularizer_terms(get_plugin(model).state.scene_stats, plugin_cfg.eps)
            if terms is not None:
                loss = regularized_loss(loss, terms, plugin_cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        window.append([float(loss.detach())] + [parts[k] for k in PARTS])
        if (step + 1) % 50 == 0 or step + 1 == steps:
            m = np.mean(window, axis=0)
            curve.append({"step": step + 1, "loss": float(m[0]), **{k: float(v) for k, v in zip(PARTS, m[1:])}})
            window = []
            if (step + 1) % 200 == 0:
                log(f"[readout {variant_name} seed {seed}] step {step + 1}/{steps} loss {m[0]:.3f} "
                    f"({time.perf_counter() - t0:.0f} s)")
    train_s = time.perf_counter() - t0
    thickness = float(np.mean([t for s in train for t in s["thickness"]])) if train else 0.2
    model.eval()
    head.eval()
    answers, scores, token_y = [], [], []
    with torch.no_grad():
        for scene in test:
            rows = scene[rows_key] if keep_code else scene["rows"][:, :9]
            with _autocast(dev):
                tokens, coords, index = encode(model, capture, rows, dev)
                out = head(tokens, coords)
            scores.append(out["token_logits"].float().cpu().numpy())
            token_y.append(token_targets(index, tokens.shape[0], scene["row_labels"]).cpu().numpy() > 0.5)
            layout = decode_output(out, thickness)
            layout.translate(scene["offset"])
            answers.append(training_layout_text(layout, scene["offset"], cfg.num_bins))
    capture.remove()
    sc, ty = (np.concatenate(scores), np.concatenate(token_y)) if scores else (np.zeros((0, 2)), np.zeros((0, 2)))
    token_auc = {name: auc_score(sc[:, j], ty[:, j]) for j, name in enumerate(("door", "window"))}
    return {"answers": answers, "train_s": train_s, "steps": steps, "curve": curve, "token_auc": token_auc,
            "final_loss": curve[-1]["loss"] if curve else None, "code_usage": code_usage(model),
            "lr_groups": [float(g["initial_lr"]) if "initial_lr" in g else float(g["lr"]) for g in opt.param_groups],
            "device": str(dev)}


def write_answers_as_layouts(answers: Sequence[str], test: Sequence[Mapping[str, Any]], pred_dir: Path,
                             num_bins: int) -> None:
    """Each answer text decoded exactly as a model's text is (bins -> metres, + the scene's shift) and written as
    the scene's metric layout under ``pred_dir``."""
    for text, scene in zip(answers, test):
        layout, _, _ = decode_to_layout(text, scene["offset"], num_bins, source=scene["id"])
        write_text(pred_dir / f"{scene['id']}.txt", layout.to_text() + "\n")


# ============================================================================================== one run
def _paths(cfg: BenchConfig) -> Dict[str, Path]:
    out = Path(cfg.out_dir) / "readout"
    return {"out": out, "runs": out / "runs", "pred": out / "pred", "meta": out / "test_metadata.csv"}


def _run_file(cfg: BenchConfig, variant: str, seed: int) -> Path:
    return _paths(cfg)["runs"] / f"{variant}_seed{seed}.json"


def load_run(cfg: BenchConfig, variant: str, seed: int, device: str) -> Optional[Dict[str, Any]]:
    path = _run_file(cfg, variant, seed)
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return data if data.get("readout_fingerprint") == readout_fingerprint(cfg, device, variant) else None


def _data(cfg: BenchConfig):
    from .prepare import data_dir_of, split_records

    root = data_dir_of(cfg)
    train_recs = split_records(root, "train", cfg.max_train_scenes, cfg)
    test_recs = split_records(root, "test", cfg.max_test_scenes, cfg)
    return root, train_recs, test_recs


def cached_scenes(cfg: BenchConfig) -> Tuple[List[Dict[str, Any]], List[Dict[str, Any]]]:
    """The train and test scenes of :func:`readout_scenes`, preprocessed once per data / host grid and kept in
    ``<out>/readout/scenes_<hash>.pt`` (every worker process loads them instead of preprocessing again)."""
    key = {k: getattr(cfg, k) for k in ("data_dir", "n_scenes", "data_seed", "scene_preset", "scene_overrides",
                                        "split", "num_bins", "readout_train_scenes", "readout_test_scenes")}
    digest = hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]
    path = _paths(cfg)["out"] / f"scenes_{digest}.pt"
    if path.is_file():
        data = torch.load(path, weights_only=False)
        return data["train"], data["test"]
    _, train_recs, test_recs = _data(cfg)
    train, test = readout_scenes(train_recs, cfg, "train"), readout_scenes(test_recs, cfg, "test")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    torch.save({"train": train, "test": test}, tmp)
    os.replace(tmp, path)
    return train, test


def readout_worker(payload: Mapping[str, Any]) -> Dict[str, Any]:
    """One (variant, seed): load the scenes, train, decode, evaluate, write the run file (a spawned process)."""
    from .prepare import load_tokenizer

    cfg = BenchConfig.from_dict(payload["cfg"])
    variant, seed, device = payload["variant"], int(payload["seed"]), payload["device"]
    os.environ.setdefault("OMP_NUM_THREADS", str(cfg.threads))

    def log(msg: str) -> None:
        print(msg, flush=True)

    train, test = cached_scenes(cfg)
    tokenizer = load_tokenizer(Path(cfg.out_dir))
    res = train_readout(variant, seed, train, test, tokenizer, cfg, device=device, log=log)
    paths = _paths(cfg)
    pred = paths["pred"] / f"{variant}_seed{seed}"
    write_answers_as_layouts(res["answers"], test, pred, cfg.num_bins)
    from .prepare import gt_dir_of

    summary, _ = evaluate_predictions(paths["meta"], gt_dir_of(cfg), pred)
    summary.update({f"token_auc_{k}": v for k, v in res["token_auc"].items()})
    data = {"readout_fingerprint": readout_fingerprint(cfg, device, variant), "variant": variant, "seed": seed,
            "metrics": summary, **res}
    write_json(_run_file(cfg, variant, seed), data)
    log(f"[readout {variant} seed {seed}] corrected F1@.25 wall {summary.get('corr_wall_f1@0.25')} door "
        f"{summary.get('corr_door_f1@0.25')} window {summary.get('corr_window_f1@0.25')} ({res['train_s']:.0f} s)")
    return {"variant": variant, "seed": seed, "ok": True}


# ============================================================================================== the whole read-out
def _metric_stats(values: Mapping[int, Optional[float]]) -> Dict[str, Any]:
    s = _stats(list(values.values()))
    return {"mean": s["mean"], "std": s["std"], "seeds": sorted(values), "values": [values[k] for k in sorted(values)],
            "n": s["n"]}


def summarize(runs: Mapping[Tuple[str, int], Mapping[str, Any]], variants: Sequence[str]) -> Dict[str, Any]:
    """``{variant: {metric: {mean, std, seeds, values, n}}}`` over the seeds (every metric of the eval summary)."""
    out: Dict[str, Any] = {}
    for v in variants:
        mine = {s: r for (vv, s), r in runs.items() if vv == v}
        if not mine:
            continue
        keys = sorted({k for r in mine.values() for k in r["metrics"]})
        out[v] = {k: _metric_stats({s: r["metrics"].get(k) for s, r in mine.items()}) for k in keys}
    return out


def _rows_for_compare(table: Mapping[str, Mapping[str, Any]]) -> Dict[str, Any]:
    return {v: {"seeds": next(iter(m.values()))["seeds"] if m else [],
                "metrics": {k: {"mean": s["mean"], "std": s["std"], "n": s["n"]} for k, s in m.items()}}
            for v, m in table.items()}


def honesty_checks(table: Mapping[str, Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """The read-out's comparisons (:data:`READOUT_COMPARISONS` x :data:`HONESTY_METRICS`): a difference counts only
    beyond 2x the pooled seed spread (:func:`.stats.compare`)."""
    rows = _rows_for_compare(table)
    out = []
    for a, b, what in READOUT_COMPARISONS:
        for m in HONESTY_METRICS:
            c = compare(rows, a, b, m)
            if c is not None:
                c["what"] = what
                if m in LOWER_BETTER:
                    c["better"] = "a" if c["diff"] < 0 else "b"
                else:
                    c["better"] = "a" if c["diff"] > 0 else "b"
                out.append(c)
    return out


def _floor_table(floors: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    grouped: Dict[str, Dict[int, Mapping[str, Any]]] = {}
    for f in floors:
        grouped.setdefault(f["variant"], {})[int(f["seed"])] = f["conditions"]["base"]["metrics"]
    out = {}
    for name, per_seed in grouped.items():
        keys = sorted({k for m in per_seed.values() for k in m})
        out[name] = {k: _metric_stats({s: m.get(k) for s, m in per_seed.items()}) for k in keys}
    return out


def run_readout(cfg: BenchConfig, device: str = "cpu", log: Log = print, command: Optional[str] = None,
                report: bool = True, train: bool = True) -> Dict[str, Any]:
    """The read-out (module docstring) over ``cfg.readout_variants`` x ``cfg.readout_seeds`` with ``cfg.jobs``
    worker processes; finished runs are reused. With ``train=False`` nothing trains: the report covers the finished
    runs and lists the missing ones (``missing``; the markdown says UNFINISHED). Writes ``<out>/readout/readout.json`` (and, with ``report``, the
    markdown and the plot beside it) and returns the JSON's content (``readout`` {variant: {metric: {mean, std,
    seeds, values, n}}}, ``floors``, ``ceiling``, ``honesty``, ...)."""
    from .floors import prior_floors, quantization_ceiling
    from .prepare import prepare_data, prepare_tokenizer, write_split_metadata
    from .run import machine_info
    from .tasks import run_workers

    t0 = time.perf_counter()
    cfg = readout_config(cfg)
    paths = _paths(cfg)
    root = prepare_data(cfg, log)
    prepare_tokenizer(Path(cfg.out_dir))
    _, train_recs, test_recs = _data(cfg)
    meta = write_split_metadata(root, [r.scene_id for r in test_recs], paths["meta"])
    floors = prior_floors(cfg, root, train_recs, test_recs, meta, log=log)
    ceiling = quantization_ceiling(cfg, test_recs, meta)
    variants = tuple(cfg.readout_variants)
    plan = [(v, int(s)) for s in cfg.readout_seeds for v in variants]
    todo = [(v, s) for v, s in plan if load_run(cfg, v, s, device) is None]
    log(f"[readout] {len(plan)} runs ({len(variants)} variants x {len(cfg.readout_seeds)} seeds), {len(todo)} to run "
        f"with {cfg.jobs} job(s), {cfg.readout_steps} steps each, {len(train_recs)} train / {len(test_recs)} test "
        f"scenes, device {device}")
    if todo and train:
        cached_scenes(cfg)  # preprocess once, before the workers start
        payloads = [{"cfg": cfg.to_dict(), "variant": v, "seed": s, "device": device} for v, s in todo]
        run_workers(readout_worker, payloads, int(cfg.jobs))
    runs, missing = {}, []
    for v, s in plan:
        r = load_run(cfg, v, s, device)
        if r is None:
            if train:
                raise RuntimeError(f"read-out run {v} seed {s} did not finish")
            missing.append(f"{v}/seed{s}")
            continue
        runs[(v, s)] = r
    if not runs:
        raise FileNotFoundError(f"no finished read-out run under {paths['runs']} for this config")
    variants = tuple(v for v in variants if any(vv == v for vv, _ in runs))
    table = summarize(runs, variants)
    result = {
        "readout_fingerprint": readout_fingerprint(cfg, device),
        "readout": table,
        "floors": _floor_table(floors),
        "ceiling": ceiling,
        "honesty": honesty_checks(table),
        "code_usage": {f"{v}/seed{s}": r.get("code_usage") for (v, s), r in runs.items()},
        "train_s": {f"{v}/seed{s}": r.get("train_s") for (v, s), r in runs.items()},
        "curves": {f"{v}/seed{s}": r.get("curve") for (v, s), r in runs.items()},
        "lr_groups": {v: next(r for (vv, _), r in runs.items() if vv == v).get("lr_groups") for v in variants},
        "missing": missing,
        "git_commit": _git_commit(),
        "config": {k: getattr(cfg, k) for k in READOUT_FIELDS + ("readout_seeds", "readout_variants", "jobs",
                                                                 "threads")},
        "rgbb_defaults": RGBBConfig().to_dict(),
        "num_train_scenes": len(train_recs), "num_test_scenes": len(test_recs),
        "device": device, "machine": machine_info(), "command": command,
        "wall_time_s": time.perf_counter() - t0,
    }
    write_json(paths["out"] / "readout.json", result)
    if report:
        from .readout_report import write_readout_report

        result["report"] = write_readout_report(result, paths["out"])
    return result


def _git_commit() -> Optional[str]:
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def load_readout(cfg: BenchConfig) -> Optional[Dict[str, Any]]:
    """The finished read-out of this config (``<out>/readout/readout.json``), or None."""
    path = _paths(readout_config(cfg))["out"] / "readout.json"
    return json.loads(path.read_text()) if path.is_file() else None
