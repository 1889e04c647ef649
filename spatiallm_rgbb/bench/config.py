"""``BenchConfig``: every knob of the synthetic ablation benchmark, with the ``quick`` and ``real`` presets.

Everything here is shared by all variants (data, host size, optimiser, schedule, steps, batch, decoding); the
variants themselves only differ as :mod:`.variants` describes. Units: metres (scenes), steps (optimiser updates).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

from .variants import DEFAULT_INTENSITIES, DEFAULT_PERTURB_FRACTION

# The real run's host: the tiny reference host ("tiny" preset: LLM hidden 64, 2 layers; Sonata-like 16/32/64)
# made a little wider and deeper so it learns the layout language within the step budget on 2 CPU cores.
REAL_LLM = dict(hidden_size=96, intermediate_size=192, num_hidden_layers=3, num_attention_heads=4, num_key_value_heads=2)
REAL_POINT: Dict[str, Any] = {}
# Scenes: SceneConfig.tiny() with one or two furniture arrangements per room (shorter answers, cheaper decoding).
REAL_SCENE: Dict[str, Any] = {"groups_per_room": (1, 2)}
# Schedule: the raw host of each encoder pretrained once (2000 steps at 3e-3), then every variant fine-tuned from it
# (400 steps at 1e-3), as the paper's variants all start from one SpatialLM checkpoint. Sizing (single seed, raw,
# 24 held-out scenes): 500 steps from scratch leave the held-out loss equal with another scene's points in place
# of the scene's own (0.680 vs 0.681 nats/token: the model answers from the language prior); 2000 steps reach
# 0.490 vs 0.498.
REAL_PRETRAIN_STEPS = 2000
REAL_STEPS = 400
REAL_LEARNING_RATE = 1e-3


@dataclass
class BenchConfig:
    """Knobs of :func:`spatiallm_rgbb.bench.run.run_bench`.

    Data:
        data_dir: the scene folder (``pcd/``, ``layout/``, ``labels/``, ``split.csv``, ``metadata.csv``); None
            means ``<out_dir>/data``, generated when missing.
        n_scenes, data_seed, scene_preset ("tiny", "default" or "reading"), scene_overrides: the generator call
            (``write_dataset(data_dir, n_scenes, data_seed, SceneConfig.<preset>().replace(**overrides))``).
        split: (train, val, test) fractions; val is written but unused (no model selection, no tuning).
        max_train_scenes / max_test_scenes: use only the first scenes of a split (None: all).
        target: the answer: "all" (walls, doors, windows, boxes), "arch" (walls, doors, windows; SpatialLM's
            ``arch`` prompt) or "walls" (walls only, ``arch`` prompt); shorter answers are learned sooner.
    Host:
        num_bins: the host's ``num_bins``: point grid 32 m / num_bins and the layout bins (coarse on purpose: fewer
            point tokens and shorter answers; 320 -> 0.1 m).
        llm_overrides / point_overrides: on the reference host's ``"tiny"`` preset.
        base_rgbb: :class:`~spatiallm_rgbb.RGBBConfig` overrides shared by *every* wrapped variant (default none:
            the package defaults).
        naive_width_factor: width of the naive-fusion semantic encoder relative to the host encoder.
    Pretraining (the stand-in for a released SpatialLM checkpoint; shared by every variant):
        pretrain_steps: steps of raw-input training of the host, once per encoder (Sonata-like, Utonia-like), before
            any variant; every variant of that encoder starts from those weights, as the paper's variants all start
            from one SpatialLM checkpoint. 0: every variant trains its host from random weights.
        pretrain_learning_rate: its peak learning rate (cosine schedule, ``warmup_steps``, AdamW, ``batch_size``).
        pretrain_seed: its seed (host init and data order).
    Training (stock ``transformers.Trainer``, identical for every variant):
        steps, batch_size, learning_rate, warmup_steps, weight_decay, max_grad_norm; cosine schedule, AdamW.
        seeds: model seeds (plugin init, the host init without pretraining, data order); ``multi_seed`` variants
            use all of them, the others the first.
    Inference / controls:
        max_new_tokens: greedy decoding budget per scene (None: longest train/test answer + 25 %, + 16).
        run_controls: decode the controls' conditions on the variants that have them.
        control_seeds: how many of the benchmark seeds (the first ones) of those variants get the controls.
        perturb_fraction: share of points re-coloured by the colour-perturbation control.
        intensities: the intensity sweep (1.0 is the plain evaluation and is not repeated).
    Reading gate (:mod:`.gate`) and probe (:mod:`.probe`):
        gate_wall_gap, gate_extent_corr: the gate's thresholds (wall-line gap in nats / token, room-extent
            correlation); the gate also needs corrected wall F1@0.25 above the constant-answer floor.
        require_gate: skip every LLM variant when the pretrained raw host fails the gate (the report says so).
        probe: run the mechanism probe (per-token door / window / furniture read-out on encoder tokens).
        probe_steps, probe_seeds, probe_learning_rate, probe_train_scenes, probe_test_scenes: its budget.
    Calibration (:mod:`.calibrate`; the door task watched over one long training run per arm):
        calibrate: run it. calibration_steps: steps per arm (from the seeded random host, lr
        ``pretrain_learning_rate``); calibration_every: steps between evaluations; calibration_variants: the arms.
    Execution:
        out_dir: results folder; per task ``runs/<variant>/seed<k>/result.json`` (finished tasks are reused when
            the config fingerprint matches).
        variants: names to run (None: all registered variants).
        jobs: parallel worker processes (one task each); threads: torch threads per process.
    """

    out_dir: str = "rgbb_bench"
    data_dir: Optional[str] = None
    n_scenes: int = 240
    data_seed: int = 0
    scene_preset: str = "tiny"
    scene_overrides: Dict[str, Any] = field(default_factory=lambda: dict(REAL_SCENE))
    split: Tuple[float, float, float] = (0.75, 0.05, 0.2)
    max_train_scenes: Optional[int] = None
    max_test_scenes: Optional[int] = 24
    target: str = "all"

    num_bins: int = 320
    llm_overrides: Dict[str, Any] = field(default_factory=lambda: dict(REAL_LLM))
    point_overrides: Dict[str, Any] = field(default_factory=lambda: dict(REAL_POINT))
    base_rgbb: Dict[str, Any] = field(default_factory=dict)
    naive_width_factor: float = 0.5

    pretrain_steps: int = 0
    pretrain_learning_rate: float = 3e-3
    pretrain_seed: int = 0

    steps: int = 500
    batch_size: int = 2
    learning_rate: float = 3e-3
    warmup_steps: int = 20
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    seeds: Tuple[int, ...] = (0, 1, 2)

    max_new_tokens: Optional[int] = None
    run_controls: bool = True
    control_seeds: int = 1
    perturb_fraction: float = DEFAULT_PERTURB_FRACTION
    intensities: Tuple[float, ...] = DEFAULT_INTENSITIES

    gate_wall_gap: float = 0.02
    gate_extent_corr: float = 0.6
    require_gate: bool = False
    probe: bool = False
    probe_steps: int = 300
    probe_seeds: Tuple[int, ...] = (0, 1, 2)
    probe_learning_rate: float = 3e-3
    probe_train_scenes: int = 60
    probe_test_scenes: int = 30
    calibrate: bool = False
    calibration_steps: int = 6000
    calibration_every: int = 1000
    calibration_variants: Tuple[str, ...] = ("raw", "rgbb_noshift")
    readout: bool = False
    readout_steps: int = 800
    readout_seeds: Tuple[int, ...] = (0, 1, 2)
    readout_variants: Tuple[str, ...] = ("raw", "rgbb_noshift", "full", "random_code")
    readout_learning_rate: float = 3e-3
    readout_train_scenes: Optional[int] = None
    readout_test_scenes: Optional[int] = None
    readout_augment: bool = True

    variants: Optional[Tuple[str, ...]] = None
    jobs: int = 1
    threads: int = 1
    preset: str = "custom"

    def __post_init__(self) -> None:
        if self.target not in ("all", "arch", "walls"):
            raise ValueError(f"BenchConfig.target must be 'all', 'arch' or 'walls', got {self.target!r}")
        self.probe_seeds = tuple(int(s) for s in self.probe_seeds)
        if self.scene_preset not in ("tiny", "default", "reading"):
            raise ValueError(f"scene_preset must be 'tiny', 'default' or 'reading', got {self.scene_preset!r}")
        if int(self.pretrain_steps) < 0:
            raise ValueError(f"BenchConfig.pretrain_steps must be >= 0, got {self.pretrain_steps!r}")
        if not self.pretrain_learning_rate > 0:
            raise ValueError(f"BenchConfig.pretrain_learning_rate must be > 0, got {self.pretrain_learning_rate}")
        for name in ("n_scenes", "num_bins", "steps", "batch_size", "jobs", "threads", "control_seeds"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"BenchConfig.{name} must be a positive integer, got {getattr(self, name)!r}")
        if not self.seeds:
            raise ValueError("BenchConfig.seeds must list at least one seed")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"BenchConfig.seeds has duplicates: {self.seeds}")
        for name in ("calibration_steps", "calibration_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"BenchConfig.{name} must be a positive integer, got {getattr(self, name)!r}")
        self.calibration_variants = tuple(self.calibration_variants)
        self.readout_seeds = tuple(int(s) for s in self.readout_seeds)
        self.readout_variants = tuple(self.readout_variants)
        if int(self.readout_steps) < 1 or not self.readout_seeds or not self.readout_variants:
            raise ValueError("BenchConfig.readout_steps must be >= 1 and readout_seeds / readout_variants non-empty")
        if not self.calibration_variants:
            raise ValueError("BenchConfig.calibration_variants must list at least one variant")
        if not self.learning_rate > 0:
            raise ValueError(f"BenchConfig.learning_rate must be > 0, got {self.learning_rate}")
        self.seeds = tuple(int(s) for s in self.seeds)
        self.split = tuple(float(x) for x in self.split)
        self.intensities = tuple(float(x) for x in self.intensities)
        if self.variants is not None:
            self.variants = tuple(self.variants)

    # ------------------------------------------------------------------------------------------ presets
    @classmethod
    def real(cls, out_dir: str = "rgbb_bench", **changes: Any) -> "BenchConfig":
        """The real run (see ``docs/bench/README.md`` for what it costs on 2 CPU cores)."""
        base = dict(out_dir=out_dir, preset="real", jobs=2, threads=1, pretrain_steps=REAL_PRETRAIN_STEPS,
                    steps=REAL_STEPS, learning_rate=REAL_LEARNING_RATE)
        base.update(changes)
        return cls(**base)

    @classmethod
    def quick(cls, out_dir: str = "rgbb_bench_quick", **changes: Any) -> "BenchConfig":
        """A smoke run of every variant and control in a few minutes: few scenes, few steps, one seed.
        Its numbers only show that the pipeline runs end to end; they do not measure the method."""
        base = dict(
            out_dir=out_dir, preset="quick", n_scenes=40, split=(0.8, 0.0, 0.2), max_test_scenes=4,
            llm_overrides={}, pretrain_steps=10, steps=30, batch_size=2, warmup_steps=3, seeds=(0,), max_new_tokens=160,
            jobs=1, threads=1,
        )
        base.update(changes)
        return cls(**base)

    # ------------------------------------------------------------------------------------------ helpers
    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    PRETRAIN_FIELDS = (
        "data_dir", "n_scenes", "data_seed", "scene_preset", "scene_overrides", "split", "max_train_scenes", "num_bins",
        "target",
        "llm_overrides", "point_overrides", "batch_size", "warmup_steps", "weight_decay", "max_grad_norm",
        "pretrain_steps", "pretrain_learning_rate", "pretrain_seed",
    )

    def pretrain_fingerprint(self) -> str:
        """A hash of what changes the pretrained host (data, host size, the pretraining schedule)."""
        d = {k: v for k, v in self.to_dict().items() if k in self.PRETRAIN_FIELDS}
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]

    PROBE_FIELDS = (
        "data_dir", "n_scenes", "data_seed", "scene_preset", "scene_overrides", "split", "num_bins", "llm_overrides",
        "point_overrides", "probe_steps", "probe_seeds", "probe_learning_rate", "probe_train_scenes",
        "probe_test_scenes",
    )

    def probe_fingerprint(self) -> str:
        """A hash of what changes the probe (data, host size, the probe's budget, the plugin's defaults: its code
        start and learning rate)."""
        from ..config import RGBBConfig

        d = {k: v for k, v in self.to_dict().items() if k in self.PROBE_FIELDS}
        defaults = RGBBConfig()
        d["plugin_defaults"] = [defaults.code_init, defaults.plugin_lr, defaults.plugin_lr_ratio]
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]

    CALIBRATION_FIELDS = PRETRAIN_FIELDS[:-3] + ("max_test_scenes", "max_new_tokens", "pretrain_learning_rate",
                                                  "pretrain_seed", "base_rgbb", "calibration_steps",
                                                  "calibration_every")

    def calibration_fingerprint(self) -> str:
        """A hash of what changes a calibration arm (data, host, schedule, evaluation points; not the arm list)."""
        d = {k: v for k, v in self.to_dict().items() if k in self.CALIBRATION_FIELDS}
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]

    def reference_fingerprint(self) -> str:
        """A hash of what changes the prior floors and the reading gate: the pretrained host, the test scenes and
        the seeds (one random floor per seed); not the fine-tuning."""
        d = {"pretrain": self.pretrain_fingerprint(), "max_test_scenes": self.max_test_scenes, "seeds": self.seeds,
             "gate": [self.gate_wall_gap, self.gate_extent_corr], "max_new_tokens": self.max_new_tokens}
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]

    def fingerprint(self) -> str:
        """A hash of everything that changes a task's result (not out_dir, variants, jobs, threads)."""
        d = self.to_dict()
        for k in ("out_dir", "variants", "jobs", "threads", "preset", "probe", "probe_steps", "probe_seeds",
                  "probe_learning_rate", "probe_train_scenes", "probe_test_scenes", "require_gate", "calibrate",
                  "calibration_steps", "calibration_every", "calibration_variants",
                  "readout", "readout_steps", "readout_seeds", "readout_variants", "readout_learning_rate",
                  "readout_train_scenes", "readout_test_scenes", "readout_augment"):
            d.pop(k, None)
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]

    @classmethod
    def from_dict(cls, data: Dict[str, Any]) -> "BenchConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown BenchConfig fields {unknown}; known: {sorted(known)}")
        return cls(**data)
