"""Fresh procedural scenes for every training sample (tier 2 of the evidence, issue 19): a decoder that never sees a
scene twice cannot memorise a fixed scene set.

* :func:`augment_scene`: SpatialLM-style augmentation, one rigid-plus-scale map ``p -> s * R_k p + t`` applied to the
  points AND the layout (``R_k`` a z-rotation by ``k * 90°``, ``s ~ U(scale_range)``, ``t`` a horizontal
  translation); the per-point groups (the code) stay in the points' order, so each point keeps its own code.
  Wall / opening sizes scale by ``s``; a box turns by ``k * 90°`` (wrapped into (-pi, pi]). Note: the host's
  positive shift subtracts the cloud's minimum, so ``t`` only moves the voxel grid's phase against the scene; the
  ``reading`` preset's outside-ground strip (``SceneConfig.room_offset``) is what puts the room at a random
  position after the shift.
* :class:`FreshScenes`: a ``torch.utils.data.IterableDataset`` of LayoutDataset-style samples (the bench's rows,
  prompt and answer), sample ``i`` made from scene ``i`` of a seeded stream (``generate_scene`` from a seed of
  ``(stream_seed, i)``), augmented from a seed of ``(stream_seed, i)``, its code the scene's ground-truth groups
  (``code="semantic"``), a per-scene random permutation of them (``"random"``) or none (``"none"``: the 9 host
  columns only). Two datasets with the same ``stream_seed`` yield the same scenes with the same augmentation, so
  every arm of one seed trains on the same stream (a paired comparison). Optionally the first ``prefetch``
  scenes are generated up front (in ``processes`` worker processes) and shared by every arm.
"""

from __future__ import annotations

import math
import multiprocessing as mp
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..data import LayoutDataset, SceneRecord
from ..layout import Layout
from ..synth import SceneConfig
from ..synth.scene import Scene, generate_scene
from .prepare import HOST_COLUMNS, TARGETS, target_layout

_SCENE_TAG = 0xF2E5
_AUGMENT_TAG = 0xA06
_RANDOM_TAG = 0x7C0D
CODES = ("semantic", "random", "none")


# ============================================================================================== augmentation
def _wrap_angle(a: float) -> float:
    """``a`` wrapped into (-pi, pi] (unchanged when already there)."""
    a = float(a)
    return a if -math.pi < a <= math.pi else float(math.pi - ((math.pi - a) % (2.0 * math.pi)))


def augmentation_params(rng: np.random.Generator, rotate: bool = True, scale_range: Optional[Tuple[float, float]] = (0.75, 1.25),
                        translate_m: float = 1.0) -> Dict[str, Any]:
    """One draw of the augmentation: ``{"k": quarter turns, "scale": s, "shift": (3,) metres}``."""
    k = int(rng.integers(4)) if rotate else 0
    s = float(rng.uniform(*scale_range)) if scale_range else 1.0
    shift = np.zeros(3)
    if translate_m > 0:
        shift[:2] = rng.uniform(-translate_m, translate_m, size=2)
    return {"k": k, "scale": s, "shift": shift}


def _rotation(k: int) -> np.ndarray:
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][int(k) % 4]
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def transform_layout(layout: Layout, k: int, scale: float, shift: Sequence[float]) -> Layout:
    """A copy of ``layout`` under ``p -> scale * R_k p + shift`` (module docstring)."""
    rot, t, s = _rotation(k), np.asarray(shift, dtype=float), float(scale)

    def tf(x, y, z):
        return s * (rot @ np.array([x, y, z], dtype=float)) + t

    out = layout.copy()
    for w in out.walls:
        w.ax, w.ay, w.az = (float(v) for v in tf(w.ax, w.ay, w.az))
        w.bx, w.by, w.bz = (float(v) for v in tf(w.bx, w.by, w.bz))
        w.height, w.thickness = float(w.height) * s, float(w.thickness) * s
    for o in list(out.doors) + list(out.windows):
        o.position_x, o.position_y, o.position_z = (float(v) for v in tf(o.position_x, o.position_y, o.position_z))
        o.width, o.height = float(o.width) * s, float(o.height) * s
    for b in out.bboxes:
        b.position_x, b.position_y, b.position_z = (float(v) for v in tf(b.position_x, b.position_y, b.position_z))
        b.angle_z = _wrap_angle(float(b.angle_z) + k * math.pi / 2) if k % 4 else b.angle_z
        b.scale_x, b.scale_y, b.scale_z = float(b.scale_x) * s, float(b.scale_y) * s, float(b.scale_z) * s
    return out


def augment_scene(points: np.ndarray, layout: Layout, params: Dict[str, Any]) -> Tuple[np.ndarray, Layout]:
    """(points, layout) under one augmentation draw (:func:`augmentation_params`); the point order is kept, so
    per-point arrays (groups, colours) stay valid as they are."""
    rot, s, t = _rotation(params["k"]), float(params["scale"]), np.asarray(params["shift"], dtype=float)
    pts = (s * (np.asarray(points, dtype=np.float64) @ rot.T) + t).astype(np.float32)
    return pts, transform_layout(layout, params["k"], s, t)


# ============================================================================================== the stream
def stream_scene_seed(stream_seed: int, index: int) -> int:
    """The generator seed of scene ``index`` of stream ``stream_seed`` (63 bits)."""
    ss = np.random.SeedSequence([_SCENE_TAG, int(stream_seed), int(index)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def _make_scene(args) -> Scene:
    seed, cfg = args
    return generate_scene(seed, cfg)


class FreshScenes(torch.utils.data.IterableDataset):
    """An endless stream of fresh, augmented training samples (module docstring).

    Args:
        tokenizer: the layout tokenizer (with the chat template).
        scene_config: the generator's :class:`~spatiallm_rgbb.synth.SceneConfig`.
        target: the answer target (a key of :data:`~spatiallm_rgbb.bench.prepare.TARGETS`).
        num_bins: the host's num_bins.
        stream_seed: the stream (scenes and augmentation draws).
        code: ``"semantic"``, ``"random"`` or ``"none"``.
        augment: apply :func:`augment_scene`; rotate / scale_range / translate_m: its draw.
        prefetch: generate scenes ``0 .. prefetch - 1`` up front (``processes`` workers); later ones on the fly.
    """

    def __init__(self, tokenizer, scene_config: SceneConfig, target: str, num_bins: int, stream_seed: int,
                 code: str = "semantic", augment: bool = True, rotate: bool = True,
                 scale_range: Optional[Tuple[float, float]] = (0.75, 1.25), translate_m: float = 1.0,
                 prefetch: int = 0, processes: int = 1, scenes: Optional[Dict[int, Scene]] = None) -> None:
        if code not in CODES:
            raise ValueError(f"FreshScenes code must be one of {CODES}, got {code!r}")
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}; expected one of {sorted(TARGETS)}")
        self.tokenizer, self.scene_config, self.target = tokenizer, scene_config, target
        self.num_bins, self.stream_seed, self.code = int(num_bins), int(stream_seed), code
        self.augment, self.rotate, self.translate_m = bool(augment), bool(rotate), float(translate_m)
        self.scale_range = tuple(scale_range) if scale_range else None
        self.scenes: Dict[int, Scene] = dict(scenes) if scenes is not None else {}
        self._sampler = LayoutDataset([], tokenizer, code_source="labels" if code != "none" else "none",
                                      num_bins=self.num_bins, detect_type=TARGETS[target][0], cache=False)
        self.prompt_ids = self._sampler.prompt_ids
        if prefetch > 0:
            self.prefetch(prefetch, processes)

    def prefetch(self, n: int, processes: int = 1) -> None:
        """Generate scenes ``0 .. n - 1`` now and keep them (shared with :meth:`with_code` copies)."""
        todo = [i for i in range(int(n)) if i not in self.scenes]
        jobs = [(stream_scene_seed(self.stream_seed, i), self.scene_config) for i in todo]
        if processes > 1 and len(jobs) > 1:
            with mp.get_context("fork").Pool(int(processes)) as pool:
                made = pool.map(_make_scene, jobs, chunksize=max(1, len(jobs) // (4 * int(processes))))
        else:
            made = [_make_scene(j) for j in jobs]
        self.scenes.update(zip(todo, made))

    def with_code(self, code: str) -> "FreshScenes":
        """The same stream (and prefetched scenes) with another code."""
        return FreshScenes(self.tokenizer, self.scene_config, self.target, self.num_bins, self.stream_seed, code,
                           self.augment, self.rotate, self.scale_range, self.translate_m, scenes=self.scenes)

    def scene(self, index: int) -> Scene:
        got = self.scenes.get(int(index))
        return got if got is not None else generate_scene(stream_scene_seed(self.stream_seed, index), self.scene_config)

    def record(self, index: int) -> SceneRecord:
        """Scene ``index`` of the stream, augmented, its layout narrowed to the target, groups = the code."""
        sc = self.scene(index)
        points, layout = sc.points, sc.layout
        if self.augment:
            rng = np.random.default_rng([_AUGMENT_TAG, self.stream_seed, int(index)])
            points, layout = augment_scene(points, layout, augmentation_params(rng, self.rotate, self.scale_range,
                                                                                self.translate_m))
        groups = np.asarray(sc.groups, dtype=np.int64)
        if self.code == "random":
            groups = groups[np.random.default_rng([_RANDOM_TAG, self.stream_seed, int(index)]).permutation(len(groups))]
        return SceneRecord(f"fresh_{self.stream_seed}_{int(index)}", points=points, colors=sc.colors,
                           layout=target_layout(layout, self.target), groups=groups)

    def sample(self, index: int) -> Dict[str, torch.Tensor]:
        """The training sample of scene ``index`` (the bench's 12-column rows; 9 with ``code="none"``)."""
        self._sampler.records = [self.record(index)]
        out = dict(self._sampler[0])
        if self.code == "none":
            out["point_clouds"] = out["point_clouds"][:, :HOST_COLUMNS]
        return out

    def __iter__(self) -> Iterator[Dict[str, torch.Tensor]]:
        info = torch.utils.data.get_worker_info()
        start, step = (0, 1) if info is None else (info.id, info.num_workers)
        index = start
        while True:
            yield self.sample(index)
            index += step


__all__ = ["FreshScenes", "augment_scene", "augmentation_params", "stream_scene_seed", "transform_layout"]
