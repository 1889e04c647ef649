"""Tier 2 of the evidence (issue 19): an LLM host that cannot memorise, trained on fresh procedural scenes.

Every training sample is a scene never seen before (:class:`~.fresh.FreshScenes`: ``reading`` scenes with
invisible openings, SpatialLM's augmentation applied to points and layout alike, the code carried with its points),
so the decoder cannot learn a fixed scene set by heart. Flow of :func:`run_llm`:

1. held-out data (written once under ``<out>/data``): ``test_scenes`` test scenes and ``floor_scenes`` scenes from
   which the prior floors pick their answers (:mod:`.floors`), both from the generator seed ``data_seed`` (the
   training stream uses other seeds); the constant and random floors;
2. the encoder's warm start (``<out>/warm/encoder.safetensors``, reused while its fingerprint matches): a short
   joint per-token read-out pretraining of the seeded host's point encoder on raw input (9 columns) and fresh
   augmented scenes of its own stream, as the joint probe of :mod:`.probe` trains it (linear head,
   class-balanced BCE), with the targets "the token holds a voxel of group g" for the four groups; or a given ``encoder_init`` file (e.g. tier 1's). One
   warm start for every arm and seed (the stand-in for a released SpatialLM encoder). The decoder is not warm
   started (seeded random, identical across arms for one seed);
3. the arms: for each seed the host is built from that seed, the warm encoder loaded, the variant's plugin
   attached (:mod:`.variants`: ``raw``, ``rgbb_noshift``, ``full``, ``random_code``), trained with the stock
   ``transformers.Trainer`` for ``steps`` on the seed's fresh stream (the same stream for every arm of a seed), the
   plugin with its own lr group when :func:`spatiallm_rgbb.train.create_rgbb_optimizer` exists; then scored on the
   held-out scenes: teacher-forced loss per line kind with the scene's own and another scene's points (wall / door
   gap), greedy decoding -> official and corrected F1, the decoded room extents' correlation with the truth;
   ``<out>/runs/<variant>/seed<k>/result.json`` (finished arms are reused; an interrupted arm resumes from its
   Trainer checkpoint);
4. the gate (:func:`~.gate.gate_verdict` on the ``raw`` arm's numbers, means over its seeds); ``gated_variants``
   run only when it passes;
5. ``<report>/llm.json`` (``gate``, ``llm`` = ``{variant: {metric: {mean, std, seeds, values}}}``, ``floors``,
   ``config``, ``machine``, ``wall_time_s``) and ``llm.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .. import RGBBConfig, get_plugin, is_wrapped, wrap
from ..codes import codes_to_groups
from .config import REAL_LLM, BenchConfig
from .decode import default_max_new_tokens, generate_layouts
from .evaluate import evaluate_predictions, extent_correlation, other_scene_nll, teacher_forced_nll
from .floors import prior_floors
from .fresh import FreshScenes
from .gate import decoded_extents, gate_verdict
from .hosts import build_host
from .io import write_json, write_text
from .llm_report import fmt as _f, plot_losses, render_markdown
from .prepare import (HOST_COLUMNS, BenchCollator, gt_dir_of, make_dataset, prepare_data, prepare_tokenizer,
                      scene_config, split_records, write_split_metadata)
from .probe import TokenCapture
from .variants import get_variants

Log = Callable[[str], None]
RESULT_FILE = "result.json"
WARM_FILE = "encoder.safetensors"
# the 4-stage Sonata-like encoder of the reading sizing / calibration (about 100-250 point tokens per scene)
READING_POINT = dict(stride=(2, 2, 2), enc_depths=(1, 1, 1, 1), enc_channels=(16, 32, 64, 64), enc_num_head=(1, 2, 4, 4),
                     enc_patch_size=(64, 64, 64, 64))
ARM_METRICS = ("wall_gap", "door_gap", "opening_gap", "nll_all", "nll_wall", "nll_door", "nll_opening",
               "extent_corr", "extent_mae_m", "wall_f1@0.25", "corr_wall_f1@0.25", "door_f1@0.25",
               "corr_door_f1@0.25", "window_f1@0.25", "corr_window_f1@0.25", "corr_layout_f1@0.25",
               "corr_opening_miss@0.25", "final_loss", "code_stem_norm", "code_stem_share", "train_time_s")
_STREAM_BASE = 1_000
_WARM_STREAM_BASE = 500_000


@dataclass
class LLMConfig:
    """Knobs of :func:`run_llm` (module docstring). Units: steps (optimiser updates), metres.

    Data: scene_preset / scene_overrides (the generator; ``invisible_openings`` on by default), target (an answer
    of :data:`~.prepare.TARGETS`), test_scenes, floor_scenes, data_seed (held-out set); augment (SpatialLM's
    training augmentation on the training stream, :mod:`.fresh`); prefetch (scenes per seed generated up front,
    in ``processes`` worker processes; 0: on the fly), workers (DataLoader workers).
    Host: num_bins, llm_overrides, point_overrides (on the reference host's ``tiny`` preset), base_rgbb.
    Warm start: warm_steps, warm_learning_rate, warm_seed; encoder_init (a safetensors file of
    ``point_backbone``'s state to use instead).
    Training: steps, batch_size, learning_rate, warmup_steps, weight_decay, max_grad_norm, seeds, save_every
    (Trainer checkpoint interval, for resuming; 0: none), bf16 (autocast on CUDA).
    Arms: variants (always), gated_variants (only when the raw arm passes the gate), gate thresholds. Without
    ``raw`` in ``variants`` the gate has no numbers and fails (a run of some arms only, to be summarized later).
    """

    out_dir: str = "rgbb_evidence_llm"
    report_dir: Optional[str] = None
    scene_preset: str = "reading"
    scene_overrides: Dict[str, Any] = field(default_factory=lambda: {"invisible_openings": True})
    target: str = "arch"
    test_scenes: int = 24
    floor_scenes: int = 24
    data_seed: int = 0
    augment: bool = True
    prefetch: int = 0
    processes: int = 1
    workers: int = 0

    num_bins: int = 320
    llm_overrides: Dict[str, Any] = field(default_factory=lambda: dict(REAL_LLM))
    point_overrides: Dict[str, Any] = field(default_factory=lambda: dict(READING_POINT))
    base_rgbb: Dict[str, Any] = field(default_factory=dict)

    warm_steps: int = 200
    warm_learning_rate: float = 3e-3
    warm_seed: int = 0
    encoder_init: Optional[str] = None

    steps: int = 600
    batch_size: int = 2
    learning_rate: float = 1e-3
    warmup_steps: int = 20
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    seeds: Tuple[int, ...] = (0,)
    save_every: int = 100
    bf16: bool = True
    max_new_tokens: Optional[int] = None

    variants: Tuple[str, ...] = ("raw", "rgbb_noshift")
    gated_variants: Tuple[str, ...] = ("full", "random_code")
    gate_wall_gap: float = 0.02
    gate_extent_corr: float = 0.6
    threads: int = 1

    def __post_init__(self) -> None:
        self.seeds = tuple(int(s) for s in self.seeds)
        self.variants, self.gated_variants = tuple(self.variants), tuple(self.gated_variants)
        get_variants(list(self.variants) + list(self.gated_variants))  # unknown names raise
        for name in ("steps", "batch_size", "test_scenes", "floor_scenes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"LLMConfig.{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.test_scenes < 3:
            raise ValueError("LLMConfig.test_scenes must be >= 3 (the extent correlation needs 3 scenes)")

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    def _hash(self, names: Sequence[str]) -> str:
        d = {k: v for k, v in self.to_dict().items() if k in names}
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]

    DATA_FIELDS = ("scene_preset", "scene_overrides", "target", "test_scenes", "floor_scenes", "data_seed", "num_bins")
    WARM_FIELDS = DATA_FIELDS[:3] + ("num_bins", "llm_overrides", "point_overrides", "warm_steps",
                                     "warm_learning_rate", "warm_seed", "encoder_init", "augment")

    def warm_fingerprint(self) -> str:
        return self._hash(self.WARM_FIELDS)

    def arm_fingerprint(self, variant: str = "raw") -> str:
        """What changes an arm's result (not the seeds / variant lists, output folders, workers, threads); for a
        wrapped variant also the package's plugin defaults (a new code start or plugin lr retrains it)."""
        skip = {"out_dir", "report_dir", "seeds", "variants", "gated_variants", "prefetch", "processes", "workers",
                "threads", "save_every", "gate_wall_gap", "gate_extent_corr"}
        d = {k: v for k, v in self.to_dict().items() if k not in skip}
        if get_variants([variant])[0].fusion == "point":
            d["rgbb_defaults"] = RGBBConfig().to_dict()
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]

    def bench_config(self) -> BenchConfig:
        """The :class:`BenchConfig` the bench's helpers (hosts, floors, decoding, evaluation) read."""
        n = self.floor_scenes + self.test_scenes
        return BenchConfig(out_dir=self.out_dir, data_dir=str(Path(self.out_dir) / "data"), n_scenes=n,
                           data_seed=self.data_seed, scene_preset=self.scene_preset,
                           scene_overrides=dict(self.scene_overrides),
                           split=(self.floor_scenes / n, 0.0, 1.0 - self.floor_scenes / n), max_test_scenes=None,
                           target=self.target, num_bins=self.num_bins, llm_overrides=dict(self.llm_overrides),
                           point_overrides=dict(self.point_overrides), base_rgbb=dict(self.base_rgbb),
                           seeds=self.seeds, max_new_tokens=self.max_new_tokens, gate_wall_gap=self.gate_wall_gap,
                           gate_extent_corr=self.gate_extent_corr, threads=self.threads, batch_size=self.batch_size)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "LLMConfig":
        return cls(**dict(data))


# ============================================================================================== device helpers
class DeviceView:
    """A dataset view whose samples' tensors live on ``device`` (the bench's scoring loops index datasets and feed
    the model directly)."""

    def __init__(self, dataset, device) -> None:
        self.dataset, self.device = dataset, torch.device(device)
        self.prompt_ids = getattr(dataset, "prompt_ids", None)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        return {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in self.dataset[index].items()}


def autocast(device, enabled: bool):
    dev = torch.device(device)
    if enabled and dev.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def machine_info(device) -> Dict[str, Any]:
    import transformers

    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    info = {"cpu": cpu, "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "transformers": transformers.__version__, "device": str(device)}
    if torch.device(device).type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


# ============================================================================================== data
@dataclass
class Held:
    """The held-out data every arm is scored on."""

    tokenizer: Any
    bench: BenchConfig
    test_recs: list
    floor_recs: list
    meta_csv: Path
    floors: list


def prepare_held_out(cfg: LLMConfig, log: Log = print) -> Held:
    bcfg = cfg.bench_config()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    root = prepare_data(bcfg, log)
    tokenizer = prepare_tokenizer(out)
    floor_recs = split_records(root, "train", None, bcfg)
    test_recs = split_records(root, "test", None, bcfg)
    meta_csv = write_split_metadata(root, [r.scene_id for r in test_recs], out / "test_metadata.csv")
    floors = prior_floors(bcfg, root, floor_recs, test_recs, meta_csv, log)
    return Held(tokenizer, bcfg, test_recs, floor_recs, meta_csv, floors)


def stream(cfg: LLMConfig, tokenizer, seed: int, code: str = "semantic", base: int = _STREAM_BASE) -> FreshScenes:
    """The fresh training stream of model seed ``seed`` (shared by every arm of that seed)."""
    return FreshScenes(tokenizer, scene_config(cfg.bench_config()), cfg.target, cfg.num_bins, base + int(seed),
                       code=code, augment=cfg.augment)


# ============================================================================================== warm start


def warm_dir(cfg: LLMConfig) -> Path:
    return Path(cfg.out_dir) / "warm"


def warm_encoder(cfg: LLMConfig, tokenizer, device="cpu", log: Log = print) -> Dict[str, Any]:
    """The encoder's warm start (module docstring, step 2); cached under ``<out>/warm``. Returns its record."""
    from safetensors.torch import save_file

    out = warm_dir(cfg)
    meta_path = out / "warm.json"
    if meta_path.is_file() and (out / WARM_FILE).is_file():
        meta = json.loads(meta_path.read_text())
        if meta.get("fingerprint") == cfg.warm_fingerprint():
            log(f"[warm] reusing {out / WARM_FILE}")
            return meta
    out.mkdir(parents=True, exist_ok=True)
    if cfg.encoder_init:
        from safetensors.torch import load_file

        state = load_file(cfg.encoder_init)
        save_file({k: v.contiguous() for k, v in state.items()}, str(out / WARM_FILE))
        meta = {"fingerprint": cfg.warm_fingerprint(), "source": str(cfg.encoder_init), "steps": None}
        write_json(meta_path, meta)
        return meta
    bcfg = cfg.bench_config()
    model = build_host("sonata", tokenizer, bcfg, cfg.warm_seed).to(device)
    capture = TokenCapture(model)
    ids = tokenizer("<|point_start|><|point_pad|><|point_end|>", add_special_tokens=False,
                    return_tensors="pt")["input_ids"].to(device)
    torch.manual_seed(cfg.warm_seed + 300_007)
    width = model.point_proj.in_features if hasattr(model.point_proj, "in_features") else model.point_proj[0].in_features
    head = torch.nn.Linear(width, 4).to(device)
    params = list(model.point_backbone.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.warm_learning_rate, weight_decay=0.0)
    scenes = stream(cfg, tokenizer, cfg.warm_seed, base=_WARM_STREAM_BASE)  # its own stream: no arm's scenes
    model.train()
    losses, t0 = [], time.perf_counter()
    for step in range(int(cfg.warm_steps)):
        sample = scenes.sample(step)  # augmented like the arms' samples; the code columns give each row's group
        groups = torch.as_tensor(codes_to_groups(sample["point_clouds"][:, HOST_COLUMNS:].numpy()), device=device)
        rows = sample["point_clouds"][:, :HOST_COLUMNS].to(device)
        capture.reset()
        with autocast(device, cfg.bf16):
            model(input_ids=ids, point_clouds=rows[None])
        tokens = capture.tokens.float()
        tok = capture.token_of_row(rows.shape[0])
        y = torch.zeros(tokens.shape[0], 4, device=device)
        y[tok, groups.long()] = 1.0  # the token holds a row of group g
        pos = y.mean(0).clamp_min(1e-3)
        loss = F.binary_cross_entropy_with_logits(head(tokens), y, pos_weight=((1 - pos) / pos).clamp(1.0, 100.0))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        losses.append(float(loss.detach()))
    capture.remove()
    state = {k: v.detach().float().cpu().contiguous() for k, v in model.point_backbone.state_dict().items()}
    save_file(state, str(out / WARM_FILE))
    meta = {"fingerprint": cfg.warm_fingerprint(), "source": "joint per-token group read-out", "steps": cfg.warm_steps,
            "learning_rate": cfg.warm_learning_rate, "seed": cfg.warm_seed, "time_s": time.perf_counter() - t0,
            "loss_first": float(np.mean(losses[:10])) if losses else None,
            "loss_last": float(np.mean(losses[-10:])) if losses else None}
    write_json(meta_path, meta)
    log(f"[warm] encoder read-out pretraining {cfg.warm_steps} steps in {meta['time_s']:.0f} s; loss "
        f"{meta['loss_first']} -> {meta['loss_last']}")
    return meta


# ============================================================================================== one arm
def arm_dir(cfg: LLMConfig, variant: str, seed: int) -> Path:
    return Path(cfg.out_dir) / "runs" / variant / f"seed{seed}"


def load_arm(cfg: LLMConfig, variant: str, seed: int) -> Optional[Dict[str, Any]]:
    path = arm_dir(cfg, variant, seed) / RESULT_FILE
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return data if data.get("fingerprint") == cfg.arm_fingerprint(variant) else None


def build_arm_model(cfg: LLMConfig, variant_name: str, tokenizer, seed: int, device="cpu"):
    """The seeded host with the warm encoder loaded and the variant's plugin attached (train mode, on device)."""
    from safetensors.torch import load_file

    variant = get_variants([variant_name])[0]
    if variant.fusion == "naive" or variant.backbone != "sonata":
        raise ValueError(f"tier 2 runs Sonata-like point variants, not {variant_name!r}")
    model = build_host("sonata", tokenizer, cfg.bench_config(), seed)
    model.point_backbone.load_state_dict(load_file(str(warm_dir(cfg) / WARM_FILE)), strict=True)
    torch.manual_seed(seed + 200_003)
    if variant.fusion == "point":
        base = RGBBConfig.from_dict({**RGBBConfig().to_dict(), **cfg.base_rgbb})
        wrap(model, variant.rgbb_config(base))
    model.train()
    return model.to(device), variant


def _optimizer(model, args):
    """The plugin's own lr group via :func:`spatiallm_rgbb.train.create_rgbb_optimizer` where it exists (wrapped
    hosts); None: the Trainer's default AdamW."""
    if not is_wrapped(model):
        return None, "trainer_default"
    try:
        from ..train import create_rgbb_optimizer
    except ImportError:
        return None, "trainer_default (create_rgbb_optimizer not in this version)"
    return create_rgbb_optimizer(model, args), "create_rgbb_optimizer"


def _training_args(cfg: LLMConfig, seed: int, work: Path, device):
    from transformers import TrainingArguments

    cuda = torch.device(device).type == "cuda"
    save = int(cfg.save_every) > 0 and int(cfg.save_every) < int(cfg.steps)
    return TrainingArguments(
        output_dir=str(work / "trainer"), per_device_train_batch_size=cfg.batch_size, max_steps=cfg.steps,
        learning_rate=cfg.learning_rate, lr_scheduler_type="cosine", warmup_steps=cfg.warmup_steps,
        weight_decay=cfg.weight_decay, max_grad_norm=cfg.max_grad_norm, logging_steps=max(1, cfg.steps // 30),
        save_strategy="steps" if save else "no", save_steps=max(1, int(cfg.save_every)), save_total_limit=1,
        report_to="none", use_cpu=not cuda, bf16=bool(cuda and cfg.bf16), remove_unused_columns=False, seed=seed,
        data_seed=seed, disable_tqdm=True, dataloader_num_workers=int(cfg.workers),
    )


def code_stem_norm(model) -> Optional[float]:
    """Frobenius norm of the plugin's code columns (W_code), None for an unwrapped host."""
    if not is_wrapped(model):
        return None
    return float(get_plugin(model).code_stem.weight.detach().float().norm())


def train_arm(cfg: LLMConfig, model, variant, train_ds, tokenizer, seed: int, work: Path, device) -> Dict[str, Any]:
    from transformers import Trainer
    from transformers.trainer_callback import PrinterCallback

    from ..train.callback import RGBBLoggingCallback
    from ..train.checkpoint import allow_numpy_rng_state
    from .train import ProgressFile

    args = _training_args(cfg, seed, work, device)
    opt, opt_name = _optimizer(model, args)
    lr_groups = None if opt is None else [{"name": g.get("name"), "lr": float(g["lr"]),
                                           "params": int(sum(p.numel() for p in g["params"]))} for g in opt.param_groups]
    callbacks = [ProgressFile(work / "progress.txt")] + ([RGBBLoggingCallback()] if is_wrapped(model) else [])
    trainer = Trainer(model=model, args=args, train_dataset=train_ds, callbacks=callbacks,
                      data_collator=BenchCollator(tokenizer.pad_token_id, keep_code=variant.uses_code),
                      optimizers=(opt, None))
    trainer.remove_callback(PrinterCallback)
    found = sorted((work / "trainer").glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
    resume = str(found[-1]) if found else None
    if resume is not None:
        allow_numpy_rng_state()
    t0 = time.perf_counter()
    trainer.train(resume_from_checkpoint=resume)
    elapsed = time.perf_counter() - t0
    history = []
    for row in trainer.state.log_history:
        if "loss" in row and "step" in row:
            history.append({"step": int(row["step"]), "loss": float(row["loss"]),
                            **{k: float(v) for k, v in row.items() if k.startswith(("code_", "loss_")) and
                               isinstance(v, (int, float))}})
    tail = [h["loss"] for h in history if h["step"] > 0.9 * cfg.steps] or [h["loss"] for h in history[-1:]]
    shutil.rmtree(work / "trainer", ignore_errors=True)
    model.eval()
    return {"train_time_s": elapsed, "steps": int(trainer.state.global_step), "loss_history": history,
            "final_loss": float(np.mean(tail)) if tail else None, "optimizer": opt_name, "lr_groups": lr_groups,
            "resumed_from": resume}


def score_arm(cfg: LLMConfig, model, variant, held: Held, work: Path, device) -> Dict[str, Any]:
    """Held-out scores of a trained arm (module docstring, step 3)."""
    bcfg, tok = held.bench, held.tokenizer
    test_ds = make_dataset(variant, held.test_recs, tok, bcfg, "test")
    view = DeviceView(test_ds, device)
    keep = variant.uses_code
    with torch.no_grad(), autocast(device, cfg.bf16):
        own = teacher_forced_nll(model, view, held.test_recs, tok, bcfg, keep_code=keep)
        other = other_scene_nll(model, view, held.test_recs, tok, bcfg, keep_code=keep)
        max_new = default_max_new_tokens([test_ds], bcfg)
        gen = generate_layouts(model, view, held.test_recs, tok, bcfg, work, keep, max_new)
    summary, full = evaluate_predictions(held.meta_csv, gt_dir_of(bcfg), work / "pred")
    write_json(work / "eval.json", full)
    ext = extent_correlation(decoded_extents(work / "pred", held.test_recs))

    def gap(key):
        a, b = own.get(key), other.get(key)
        return None if a is None or b is None else b - a

    metrics = {**summary, **own, **{f"{k}_other": v for k, v in other.items()},
               "wall_gap": gap("nll_wall"), "door_gap": gap("nll_door"), "opening_gap": gap("nll_opening"),
               "extent_corr": ext["extent_corr"], "extent_mae_m": ext["extent_mae_m"],
               "code_stem_norm": code_stem_norm(model)}
    return {"metrics": metrics, "generation": gen}


def run_arm(cfg: LLMConfig, variant_name: str, seed: int, held: Held, device="cpu", log: Log = print,
            scenes: Optional[FreshScenes] = None) -> Dict[str, Any]:
    """Train and score one (variant, seed) arm, or reuse its finished result."""
    done = load_arm(cfg, variant_name, seed)
    if done is not None:
        log(f"[{variant_name} seed {seed}] reusing {arm_dir(cfg, variant_name, seed) / RESULT_FILE}")
        return done
    work = arm_dir(cfg, variant_name, seed)
    stamp = work / "fingerprint.txt"
    if stamp.is_file() and stamp.read_text().strip() != cfg.arm_fingerprint(variant_name):
        shutil.rmtree(work)  # an unfinished arm of another configuration
    work.mkdir(parents=True, exist_ok=True)
    stamp.write_text(cfg.arm_fingerprint(variant_name) + "\n")
    torch.manual_seed(seed)
    model, variant = build_arm_model(cfg, variant_name, held.tokenizer, seed, device)
    code = "none" if not variant.uses_code else ("random" if variant.code == "random" else "semantic")
    base = scenes if scenes is not None else stream(cfg, held.tokenizer, seed)
    train_ds = base.with_code(code)
    log(f"[{variant_name} seed {seed}] training {cfg.steps} steps x batch {cfg.batch_size} on fresh scenes ({device})")
    train = train_arm(cfg, model, variant, train_ds, held.tokenizer, seed, work, device)
    t0 = time.perf_counter()
    scored = score_arm(cfg, model, variant, held, work, device)
    last = train["loss_history"][-1] if train["loss_history"] else {}
    scored["metrics"].update({"final_loss": train["final_loss"], "train_time_s": train["train_time_s"],
                              "code_stem_share": last.get("code_stem_share")})
    result = {"variant": variant_name, "label": variant.label, "seed": seed,
              "fingerprint": cfg.arm_fingerprint(variant_name), "rgbb_config": (variant.rgbb_config(RGBBConfig.from_dict(
                  {**RGBBConfig().to_dict(), **cfg.base_rgbb})).to_dict() if variant.fusion == "point" else None),
              "train": train, "score_time_s": time.perf_counter() - t0, "scenes_seen": cfg.steps * cfg.batch_size,
              **scored}
    write_json(work / RESULT_FILE, result)
    m = scored["metrics"]
    log(f"[{variant_name} seed {seed}] done: loss {_f(train['final_loss'])}, wall gap {_f(m['wall_gap'])}, door gap "
        f"{_f(m['door_gap'])}, extent r {_f(m['extent_corr'])}, corr wall F1 {_f(m.get('corr_wall_f1@0.25'))}, corr "
        f"door F1 {_f(m.get('corr_door_f1@0.25'))}, W_code {_f(m['code_stem_norm'])}")
    return result



# ============================================================================================== summary
def aggregate(results: Sequence[Mapping[str, Any]], metrics: Sequence[str] = ARM_METRICS) -> Dict[str, Any]:
    """``{variant: {metric: {mean, std, seeds, values}}}`` over the seeds (std: sample std, None for one seed)."""
    out: Dict[str, Any] = {}
    for r in results:
        out.setdefault(r["variant"], [])
        out[r["variant"]].append(r)
    table: Dict[str, Any] = {}
    for variant, rows in out.items():
        rows = sorted(rows, key=lambda r: r["seed"])
        table[variant] = {}
        for m in metrics:
            vals = [(r["seed"], r["metrics"].get(m)) for r in rows]
            ok = [v for _, v in vals if v is not None]
            table[variant][m] = {"mean": float(np.mean(ok)) if ok else None,
                                 "std": float(np.std(ok, ddof=1)) if len(ok) > 1 else None,
                                 "seeds": [s for s, _ in vals], "values": [v for _, v in vals]}
    return table


def llm_gate(table: Mapping[str, Any], floors: Sequence[Mapping[str, Any]], cfg: LLMConfig) -> Dict[str, Any]:
    """The reading gate on the raw arm (means over its seeds) against the constant-answer floor."""
    raw = table.get("raw") or {}
    const = next((f for f in floors if f["variant"] == "floor_constant"), None)
    const_f1 = None if const is None else const["conditions"]["base"]["metrics"].get("corr_wall_f1@0.25")
    bcfg = cfg.bench_config()
    gate = gate_verdict((raw.get("wall_gap") or {}).get("mean"), (raw.get("extent_corr") or {}).get("mean"),
                        (raw.get("corr_wall_f1@0.25") or {}).get("mean"), const_f1, bcfg)
    gate["arm"] = "raw (mean over seeds " + ", ".join(str(s) for s in (raw.get("wall_gap") or {}).get("seeds", [])) + ")"
    gate["constant_wall_f1"] = None if const is None else const["conditions"]["base"]["metrics"].get("wall_f1@0.25")
    return gate


def floor_table(floors: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    keep = ("wall_f1@0.25", "corr_wall_f1@0.25", "door_f1@0.25", "corr_door_f1@0.25", "window_f1@0.25",
            "corr_window_f1@0.25", "corr_layout_f1@0.25", "corr_opening_miss@0.25")
    out: Dict[str, Any] = {}
    for f in floors:
        m = f["conditions"]["base"]["metrics"]
        out.setdefault(f["variant"], []).append({k: m.get(k) for k in keep})
    return {k: {m: float(np.mean([r[m] for r in rows if r[m] is not None])) if any(r[m] is not None for r in rows)
                else None for m in rows[0]} for k, rows in out.items()}


# ============================================================================================== driver
def run_arms(cfg: LLMConfig, names: Sequence[str], seeds: Sequence[int], held: Held, device="cpu", log: Log = print,
             deadline: Optional[float] = None) -> Tuple[List[Dict[str, Any]], List[str]]:
    """Run (or reuse) the arms ``names`` x ``seeds``, seed by seed (the arms of one seed share its stream). With a
    ``deadline`` (``time.time()`` seconds) an arm is not started when the slowest arm so far would end past it.
    Returns (results, skipped arm names)."""
    results, skipped, slowest = [], [], 0.0
    for seed in seeds:
        scenes = stream(cfg, held.tokenizer, seed)
        if cfg.prefetch > 0 and any(load_arm(cfg, v, seed) is None for v in names):
            t0 = time.perf_counter()
            scenes.prefetch(min(cfg.prefetch, cfg.steps * cfg.batch_size + 64), cfg.processes)
            log(f"[stream seed {seed}] {len(scenes.scenes)} scenes generated in {time.perf_counter() - t0:.0f} s")
        for v in names:
            if load_arm(cfg, v, seed) is None and deadline is not None and time.time() + slowest > deadline:
                skipped.append(f"{v}/seed{seed}")
                continue
            t0 = time.perf_counter()
            results.append(run_arm(cfg, v, seed, held, device, log, scenes))
            slowest = max(slowest, time.perf_counter() - t0)
    return results, skipped


def _arms_worker(cfg_dict, names, seed, device, deadline, queue) -> None:
    """One seed's arms in a spawned process (:func:`run_llm` with ``parallel_seeds``); puts the skipped arms, or
    the error text, on ``queue``."""
    try:
        cfg = LLMConfig.from_dict(cfg_dict)
        torch.set_num_threads(int(cfg.threads))
        held = prepare_held_out(cfg, log=lambda s: None)
        _, skipped = run_arms(cfg, names, [seed], held, device, lambda s: print(s, flush=True), deadline)
        queue.put((seed, skipped, None))
    except BaseException as exc:  # noqa: BLE001 - reported by the parent
        import traceback

        queue.put((seed, [], f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))


def _run_arm_sets(cfg: LLMConfig, names: Sequence[str], held: Held, device, log: Log, deadline: Optional[float],
                  parallel_seeds: bool) -> Tuple[List[Dict[str, Any]], List[str]]:
    if not parallel_seeds or len(cfg.seeds) < 2:
        return run_arms(cfg, names, cfg.seeds, held, device, log, deadline)
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # CUDA in the children; not daemonic, so their DataLoader workers may fork
    queue = ctx.Queue()
    procs = [ctx.Process(target=_arms_worker, args=(cfg.to_dict(), list(names), s, str(device), deadline, queue))
             for s in cfg.seeds]
    for p in procs:
        p.start()
    got = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    errors = [f"seed {s}: {e}" for s, _, e in got if e]
    if errors:
        raise RuntimeError("tier-2 arms failed:\n" + "\n".join(errors))
    skipped = [a for _, sk, _ in sorted(got, key=lambda g: g[0]) for a in sk]
    results = [r for s in cfg.seeds for v in names if (r := load_arm(cfg, v, s)) is not None]
    return results, skipped


def run_llm(cfg: LLMConfig, device="cpu", log: Log = print, command: Optional[str] = None,
            budget_s: Optional[float] = None, parallel_seeds: bool = False, note: Optional[str] = None) -> Dict[str, Any]:
    """Tier 2 end to end (module docstring). ``budget_s``: no arm is started that the slowest arm so far says would
    end past it (the report lists the arms left out). ``parallel_seeds``: one spawned process per seed, all on
    ``device`` at once (a small host leaves a GPU mostly idle). Returns the ``llm.json`` content."""
    t_start = time.perf_counter()
    deadline = None if budget_s is None else time.time() + float(budget_s)
    torch.set_num_threads(int(cfg.threads))
    held = prepare_held_out(cfg, log)
    warm = warm_encoder(cfg, held.tokenizer, device, log)
    results, skipped = _run_arm_sets(cfg, cfg.variants, held, device, log, deadline, parallel_seeds)
    table = aggregate(results)
    gate = llm_gate(table, held.floors, cfg)
    log(f"[gate] {'PASSED' if gate['passed'] else 'FAILED'}: wall gap {_f(gate['wall_gap'], 4)}, extent corr "
        f"{_f(gate['extent_corr'])}, corrected wall F1 {_f(gate['wall_f1_corrected'])} vs constant "
        f"{_f(gate['constant_wall_f1_corrected'])}")
    gated = [v for v in cfg.gated_variants if v not in cfg.variants]
    if gate["passed"] and gated:
        more, more_skipped = _run_arm_sets(cfg, gated, held, device, log, deadline, parallel_seeds)
        results, skipped = results + more, skipped + more_skipped
        table = aggregate(results)
    report = {"gate": gate, "llm": table, "floors": floor_table(held.floors), "warm_start": warm,
              "config": cfg.to_dict(), "machine": machine_info(device), "wall_time_s": time.perf_counter() - t_start,
              "command": command, "note": note, "skipped_for_budget": skipped,
              "not_run_gate_failed": [] if gate["passed"] else gated,
              "arms": [{k: r[k] for k in ("variant", "seed", "train", "generation", "scenes_seen")} for r in results]}
    rdir = Path(cfg.report_dir or cfg.out_dir)
    write_json(rdir / "llm.json", report)
    write_text(rdir / "llm.md", render_markdown(report))
    with contextlib.suppress(Exception):  # a plot is a convenience: never lose the numbers for it
        plot_losses(report, rdir / "llm_loss.png")
    return report


__all__ = ["LLMConfig", "aggregate", "llm_gate", "run_arm", "run_llm", "warm_encoder"]


# ============================================================================================== command line
def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m spatiallm_rgbb.bench.llm``: tier 2 on this machine (the CPU run; the GPU run is
    ``benchmarks/evidence_gpu.py``). Every LLMConfig field can be set with ``--set name=JSON``."""
    import argparse
    import shlex
    import sys

    p = argparse.ArgumentParser(prog="python -m spatiallm_rgbb.bench.llm", description=main.__doc__)
    p.add_argument("--out", required=True, help="work folder (scenes, warm start, arms; finished ones are reused)")
    p.add_argument("--report", default=None, help="folder of llm.json / llm.md / llm_loss.png (default --out)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--set", action="append", default=[], metavar="NAME=JSON", help="an LLMConfig field")
    p.add_argument("--prepare_only", action="store_true", help="held-out data, floors and the warm start only")
    p.add_argument("--budget_min", type=float, default=None, help="start no arm that would end past this")
    p.add_argument("--note", default=None, help="a paragraph for the report (how the arms were run, the machine)")
    args = p.parse_args(argv)
    fields = {"out_dir": args.out, "report_dir": args.report}
    for item in args.set:
        name, _, value = item.partition("=")
        try:
            fields[name] = json.loads(value)
        except json.JSONDecodeError:
            fields[name] = value
    cfg = LLMConfig(**fields)
    log = lambda s: print(s, flush=True)  # noqa: E731
    given = list(argv if argv is not None else sys.argv[1:])
    if args.note is not None and args.note in given:  # the note is printed below the command, not in it
        given[given.index(args.note)] = "'<the note below>'"
    command = "python -m spatiallm_rgbb.bench.llm " + " ".join(a if a == "'<the note below>'" else shlex.quote(a)
                                                               for a in given)
    if args.prepare_only:
        torch.set_num_threads(int(cfg.threads))
        held = prepare_held_out(cfg, log)
        warm_encoder(cfg, held.tokenizer, args.device, log)
        return 0
    run_llm(cfg, args.device, log, command=command,
            budget_s=None if args.budget_min is None else 60 * args.budget_min, note=args.note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
