"""Fresh procedural scenes for every training sample (tier 2 of the evidence, issue 19): a decoder that never sees a
scene twice cannot memorise a fixed scene set.

* the augmentation is the project's SpatialLM training augmentation (:mod:`spatiallm_rgbb.data.augment`, through
  :class:`~spatiallm_rgbb.data.LayoutDataset`'s ``augment``): a z-rotation in 90° steps and a scale U(0.75, 1.25)
  about the cloud's bounding-box centre, applied to the points AND the layout, sparse boxes dropped, train-mode grid
  sampling (a random point per voxel, its code that very point's); the per-point groups (the code) are computed
  before it and follow their points. There is no translation: the host's positive shift subtracts the cloud's
  minimum, which cancels any translation of the whole scene exactly; the ``reading`` preset's outside-ground strip
  (``SceneConfig.room_offset``) is what puts the room at a random position after the shift.
* :class:`FreshScenes`: a ``torch.utils.data.IterableDataset`` of LayoutDataset-style samples (the bench's rows,
  prompt and answer), sample ``i`` made from scene ``i`` of a seeded stream (``generate_scene`` from a seed of
  ``(stream_seed, i)``), augmented with a generator seeded by ``(stream_seed, i)`` only, its code the scene's ground-truth groups
  (``code="semantic"``), a per-scene random permutation of them (``"random"``) or none (``"none"``: the 9 host
  columns only). Two datasets with the same ``stream_seed`` yield the same scenes with the same augmentation, so
  every arm of one seed trains on the same stream (a paired comparison). Optionally the first ``prefetch``
  scenes are generated up front (in ``processes`` worker processes) and shared by every arm.
"""

from __future__ import annotations

import multiprocessing as mp
from typing import Dict, Iterator, Optional

import numpy as np
import torch

from ..data import LayoutDataset, SceneRecord
from ..synth import SceneConfig
from ..synth.scene import Scene, generate_scene
from .prepare import HOST_COLUMNS, TARGETS, target_layout

_SCENE_TAG = 0xF2E5
_AUGMENT_TAG = 0xA06
_RANDOM_TAG = 0x7C0D
CODES = ("semantic", "random", "none")


# ============================================================================================== the stream
def stream_scene_seed(stream_seed: int, index: int) -> int:
    """The generator seed of scene ``index`` of stream ``stream_seed`` (63 bits)."""
    ss = np.random.SeedSequence([_SCENE_TAG, int(stream_seed), int(index)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


class _StreamSampler(LayoutDataset):
    """The LayoutDataset path for one record at a time, its augmentation drawn from ``(stream_seed, index)`` alone
    (LayoutDataset mixes in the access count and the DataLoader worker's seed), so every arm of a seed sees the
    same draws."""

    def __init__(self, *args, stream_seed: int = 0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.stream_seed, self.index = int(stream_seed), 0

    def _rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([_AUGMENT_TAG, self.stream_seed, int(self.index)])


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
        augment: SpatialLM's training augmentation (module docstring).
        prefetch: generate scenes ``0 .. prefetch - 1`` up front (``processes`` workers); later ones on the fly.
    """

    def __init__(self, tokenizer, scene_config: SceneConfig, target: str, num_bins: int, stream_seed: int,
                 code: str = "semantic", augment: bool = True, prefetch: int = 0, processes: int = 1, scenes: Optional[Dict[int, Scene]] = None) -> None:
        if code not in CODES:
            raise ValueError(f"FreshScenes code must be one of {CODES}, got {code!r}")
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}; expected one of {sorted(TARGETS)}")
        self.tokenizer, self.scene_config, self.target = tokenizer, scene_config, target
        self.num_bins, self.stream_seed, self.code = int(num_bins), int(stream_seed), code
        self.augment = bool(augment)
        self.scenes: Dict[int, Scene] = dict(scenes) if scenes is not None else {}
        self._sampler = _StreamSampler([], tokenizer, code_source="labels" if code != "none" else "none",
                                       num_bins=self.num_bins, detect_type=TARGETS[target][0], cache=False,
                                       augment=self.augment, stream_seed=self.stream_seed)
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
                           self.augment, scenes=self.scenes)

    def scene(self, index: int) -> Scene:
        got = self.scenes.get(int(index))
        return got if got is not None else generate_scene(stream_scene_seed(self.stream_seed, index), self.scene_config)

    def record(self, index: int) -> SceneRecord:
        """Scene ``index`` of the stream before augmentation: layout narrowed to the target, groups = the code."""
        sc = self.scene(index)
        groups = np.asarray(sc.groups, dtype=np.int64)
        if self.code == "random":
            groups = groups[np.random.default_rng([_RANDOM_TAG, self.stream_seed, int(index)]).permutation(len(groups))]
        return SceneRecord(f"fresh_{self.stream_seed}_{int(index)}", points=sc.points, colors=sc.colors,
                           layout=target_layout(sc.layout, self.target), groups=groups)

    def sample(self, index: int) -> Dict[str, torch.Tensor]:
        """The training sample of scene ``index`` (the bench's 12-column rows; 9 with ``code="none"``)."""
        self._sampler.records, self._sampler.index = [self.record(index)], int(index)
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


__all__ = ["FreshScenes", "stream_scene_seed"]
