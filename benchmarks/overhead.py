"""Wrapped vs unwrapped overhead of the RGBB adapter (issue 6), measured in one process on the same inputs.

For every (host size, encoder) one worker process builds the host once and, for each point count and operation,
times the SAME model object unwrapped and wrapped (``spatiallm_rgbb.wrap`` / ``unwrap`` alternate on it; the plugin
weights are restored identically after every re-wrap) on the same input, interleaved within every repeat, with the
order reversed on odd repeats (ABBA), after warm-up runs. Every ratio is a *paired* ratio: wrapped time of repeat i
over unwrapped time of repeat i; the summary is the median of the paired ratios with their IQR and min-max.

Measured per run:
- ``wall_s`` / ``cpu_s``: wall-clock and process CPU time of the whole operation (CPU time is robust to other jobs
  on a shared machine when torch runs one thread);
- ``encoder_wall_s`` / ``encoder_cpu_s``: the outermost point-backbone call (input hook, encoder, the class-filtered
  passes and the shift) timed by hooks around the backbone;
- ``peak_delta_bytes``: peak memory above the pre-run level. CPU: the peak of live C-heap bytes, counted by a small
  malloc interposer compiled and preloaded into the worker processes (:data:`MALLOC_SHIM_SOURCE`; torch's CPU
  allocator goes through ``posix_memalign``), the analogue of ``torch.cuda.max_memory_allocated``; where it is not
  available, the resident set. ``rss_peak_delta_bytes``: the resident-set high-water mark above the pre-run level
  (reset through ``/proc/self/clear_refs`` after ``gc.collect`` and glibc ``malloc_trim(0)``), which also counts
  freed-but-cached heap and fragmentation. CUDA: ``max_memory_allocated``. ``peak_bytes`` = model state (weights
  and buffers) + ``peak_delta_bytes``.

Operations: ``prefill`` (no-grad full host forward with the point cloud, as the first step of ``generate``),
``train_frozen`` / ``train_full`` (one forward + backward with labels; point encoder frozen / trained, the LLM and
projector trained in both). Variants: ``unwrapped``; ``auto`` (the exact default); ``separate`` (one encoder call
per group); ``nograd`` (``prototype_grad="never"``); ``codefrozen`` (the stem's code columns frozen);
``approx@B`` (``prototype_point_budget=B``), whose prototypes are compared to the exact ones by cosine. Each (host, encoder) runs in a fresh worker process.

Run ``python benchmarks/overhead.py --help``; see benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

SCHEMA = "spatiallm_rgbb.benchmarks.overhead/1"
HOSTS = ("tiny", "spatiallm1.1")
ENCODERS = ("sonata", "utonia")
OPS = ("prefill", "train_frozen", "train_full")
EXACT_VARIANTS = ("unwrapped", "auto", "separate", "nograd", "codefrozen")
APPROX_PREFIX = "approx@"  # "approx@4096": prototype_point_budget=4096
DEFAULT_POINTS = (10_000, 50_000, 100_000)
DEFAULT_SCENE_SEED = 6  # synth scene with foreground fraction ~0.63-0.67 (2 rooms, 33 m^2)
NUM_BINS = 1280
REPO = Path(__file__).resolve().parents[1]
DEFAULT_PLANS = {
    "tiny": "prefill=10000,50000,100000;train_frozen=10000,50000;train_full=10000",
    "spatiallm1.1": "prefill=10000,50000,100000;train_frozen=50000;train_full=10000",
    "spatiallm1.1/utonia": "prefill=50000",
}
QUICK_PLANS = {
    "tiny": "prefill=10000,50000;train_frozen=10000;train_full=10000",
    "spatiallm1.1": "prefill=10000",
    "spatiallm1.1/utonia": "",
}
DEFAULT_BUDGETS = {"tiny": (1024, 4096, 16384), "spatiallm1.1": (8192,)}


# ----------------------------------------------------------------------------------------------------- inputs
@dataclass
class BenchInput:
    """One benchmark input: a synthetic scene voxelized like SpatialLM and subsampled to ``n_points`` rows.

    Attributes:
        n_points: N rows.
        rows: (N, 12) float32 ``[grid(3), xyz(3) m, rgb(3), code(3)]`` (the host's rows + the RGBB code).
        foreground_fraction: f, the fraction of rows with a non-black code.
        group_counts: rows per group (other, furniture, wall, opening).
        prompt_ids: (P,) long SpatialLM prompt with the point span.
        answer_ids: (A,) long layout text of the scene + end token (training target).
        scene_seed, points_per_m2: how the scene was generated.
        voxels: voxels of the preprocessed scene before subsampling.
    """

    n_points: int
    rows: torch.Tensor
    foreground_fraction: float
    group_counts: Dict[str, int]
    prompt_ids: torch.Tensor
    answer_ids: torch.Tensor
    scene_seed: int
    points_per_m2: float
    voxels: int

    def describe(self) -> Dict[str, Any]:
        return {
            "n_points": self.n_points,
            "foreground_fraction": round(self.foreground_fraction, 4),
            "floor_1_plus_f": round(1.0 + self.foreground_fraction, 4),
            "group_counts": self.group_counts,
            "scene_seed": self.scene_seed,
            "points_per_m2": round(self.points_per_m2, 1),
            "voxels_before_subsampling": self.voxels,
            "prompt_tokens": int(self.prompt_ids.numel()),
            "answer_tokens": int(self.answer_ids.numel()),
        }


def make_input(n_points: int, tokenizer, scene_seed: int = DEFAULT_SCENE_SEED, sample_seed: int = 0) -> BenchInput:
    """Generate the synth scene ``scene_seed`` dense enough for ``n_points`` voxels, preprocess it, subsample.

    The density is raised until the 2.5 cm voxelization holds at least ``n_points`` voxels; then ``n_points`` rows
    are drawn uniformly without replacement (seeded) and kept in the host's row order.

    Raises:
        ValueError: ``n_points`` < 64, or the scene cannot reach ``n_points`` voxels.
    """
    from spatiallm_rgbb.codes import GROUP_NAMES
    from spatiallm_rgbb.data.dataset import training_layout_text
    from spatiallm_rgbb.data.preprocess import preprocess_point_cloud
    from spatiallm_rgbb.models.tokenizer import build_prompt
    from spatiallm_rgbb.synth import SceneConfig, generate_scene

    n_points = int(n_points)
    if n_points < 64:
        raise ValueError(f"n_points must be >= 64 (the encoders need a few voxels per group), got {n_points}")
    ppm = max(20.0, 300.0 * n_points / 50_000 * 1.2)
    for _ in range(8):
        scene = generate_scene(scene_seed, SceneConfig().replace(points_per_m2=ppm))
        pre = preprocess_point_cloud(scene.points, scene.colors, groups=scene.groups, num_bins=NUM_BINS)
        if pre.point_cloud.shape[0] >= n_points:
            break
        ppm *= 1.5
    else:
        raise ValueError(
            f"scene {scene_seed} reaches only {pre.point_cloud.shape[0]} voxels at {ppm:.0f} points/m^2; "
            f"asked for {n_points} points: pick a larger scene (--scene-seed) or fewer points"
        )
    rng = np.random.default_rng(sample_seed)
    keep = np.sort(rng.choice(pre.point_cloud.shape[0], n_points, replace=False))
    rows = torch.as_tensor(np.ascontiguousarray(pre.point_cloud[keep]), dtype=torch.float32)
    groups = pre.groups[keep]
    counts = np.bincount(groups, minlength=4)
    prompt = tokenizer(build_prompt(tokenizer), add_special_tokens=False)["input_ids"]
    answer = tokenizer(training_layout_text(scene.layout, pre.offset, NUM_BINS), add_special_tokens=False)["input_ids"]
    answer += tokenizer(tokenizer.eos_token, add_special_tokens=False)["input_ids"]
    return BenchInput(
        n_points=n_points,
        rows=rows,
        foreground_fraction=float((groups > 0).mean()),
        group_counts={name: int(c) for name, c in zip(GROUP_NAMES, counts)},
        prompt_ids=torch.tensor(prompt, dtype=torch.long),
        answer_ids=torch.tensor(answer, dtype=torch.long),
        scene_seed=int(scene_seed),
        points_per_m2=float(ppm),
        voxels=int(pre.point_cloud.shape[0]),
    )


# ------------------------------------------------------------------------------------------------------- hosts
def build_host(size: str, encoder: str, seed: int = 0, vocab_size: Optional[int] = None):
    """The reference host of ``size`` ("tiny" | "spatiallm1.1") with a Sonata-like or Utonia-like encoder.

    Random weights (seeded); drop path 0 and no order shuffling, so every run computes the same thing.
    ``vocab_size`` widens the embedding / LM head beyond the reference tokenizer's 600 tokens (Qwen2: 151936);
    the extra rows are never indexed. Returns ``(model, tokenizer)`` in eval mode.
    """
    import spatiallm_rgbb as rgbb
    from spatiallm_rgbb.models.reference import build_reference_host

    if encoder not in ENCODERS:
        raise ValueError(f"encoder must be one of {ENCODERS}, got {encoder!r}")
    overrides = {"vocab_size": int(vocab_size)} if vocab_size else None
    model, tokenizer = build_reference_host(size, seed=seed, llm_overrides=overrides)
    if encoder == "utonia":
        from spatiallm_rgbb.models.utonia_like import utonia_like_base, utonia_like_tiny

        torch.manual_seed(seed + 1)
        module = utonia_like_base() if size == "spatiallm1.1" else utonia_like_tiny()
        rgbb.swap_backbone(model, "utonia", module=module)
    model.eval()
    return model, tokenizer


def approx_variant(budget: int) -> str:
    """The variant name of the approximate mode with ``prototype_point_budget=budget``."""
    if int(budget) < 1:
        raise ValueError(f"prototype point budget must be >= 1, got {budget}")
    return f"{APPROX_PREFIX}{int(budget)}"


def check_variant(variant: str) -> str:
    """``variant`` if it is "unwrapped", "auto", "separate", "nograd", "codefrozen" or "approx@<budget>"."""
    if variant in EXACT_VARIANTS:
        return variant
    if variant.startswith(APPROX_PREFIX) and variant[len(APPROX_PREFIX):].isdigit() and int(variant[len(APPROX_PREFIX):]) >= 1:
        return variant
    raise ValueError(f"variant must be one of {EXACT_VARIANTS} or '{APPROX_PREFIX}<budget>', got {variant!r}")


def variant_config(variant: str):
    """The ``RGBBConfig`` of a wrapped variant: "auto" (the default), "separate" (one encoder call per group),
    "nograd" (``prototype_grad="never"``: filtered passes without autograd even when the encoder trains),
    "codefrozen" (``train_code_stem=False``: the stem's code columns fixed, so with a frozen encoder nothing
    back-propagates into the encoder),
    "approx@<budget>" (``prototype_point_budget=budget``)."""
    from spatiallm_rgbb import RGBBConfig

    check_variant(variant)
    if variant == "auto":
        return RGBBConfig()
    if variant == "codefrozen":
        return RGBBConfig(train_code_stem=False)
    if variant == "separate":
        return RGBBConfig(prototype_passes="separate")
    if variant == "nograd":
        return RGBBConfig(prototype_grad="never")
    if variant.startswith(APPROX_PREFIX):
        return RGBBConfig(prototype_point_budget=int(variant[len(APPROX_PREFIX):]))
    raise ValueError(f"{variant!r} is not a wrapped variant")


class PrototypeCapture:
    """Forward pre-hook on the plugin's shift module: keeps the (3, C) prototypes and (3,) presence of each call."""

    def __init__(self) -> None:
        self.items: List[Tuple[torch.Tensor, torch.Tensor]] = []

    def __call__(self, module, args):
        self.items.append((args[1].detach().float().cpu().clone(), args[2].detach().cpu().clone()))


class VariantSwitcher:
    """Puts one host object into a variant: unwrapped, or wrapped with that variant's config.

    The plugin weights of the first wrap are saved and loaded into every later wrap, so all wrapped variants
    compute with identical weights.
    """

    def __init__(self, model, seed: int = 0) -> None:
        self.model = model
        self.seed = int(seed)
        self.state: Optional[Dict[str, torch.Tensor]] = None
        self.current = "unwrapped"
        self.capture = PrototypeCapture()

    def set(self, variant: str) -> None:
        import spatiallm_rgbb as rgbb

        check_variant(variant)
        if rgbb.is_wrapped(self.model):
            rgbb.unwrap(self.model)
        self.current = variant
        if variant == "unwrapped":
            return
        torch.manual_seed(self.seed)
        rgbb.wrap(self.model, variant_config(variant))
        plugin = rgbb.get_plugin(self.model)
        if self.state is None:
            self.state = {k: v.detach().clone() for k, v in plugin.state_dict().items()}
        else:
            plugin.load_state_dict(self.state)
        plugin.shift.register_forward_pre_hook(self.capture)

    def calls(self) -> Dict[str, int]:
        import spatiallm_rgbb as rgbb

        if not rgbb.is_wrapped(self.model):
            return {"backbone": 0, "filtered": 0}
        calls = rgbb.get_plugin(self.model).runtime.calls
        return {"backbone": int(calls["backbone"]), "filtered": int(calls["filtered"])}


# -------------------------------------------------------------------------------------------- measurement
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class EncoderTimer:
    """Times the outermost call of the point backbone (nested class-filtered passes included).

    A forward pre-hook registered first and a forward hook registered last, so the interval covers the RGBB input
    hook, the encoder, the shift hook's filtered passes and the shift. Register once, before any wrap.
    """

    def __init__(self, backbone: torch.nn.Module, device: torch.device) -> None:
        self.device = device
        self.depth = 0
        self.wall = 0.0
        self.cpu = 0.0
        self.calls = 0
        self._start = (0.0, 0.0)
        self.handles = [
            backbone.register_forward_pre_hook(self._pre, prepend=True),
            backbone.register_forward_hook(self._post),
        ]

    def reset(self) -> None:
        self.depth, self.wall, self.cpu, self.calls = 0, 0.0, 0.0, 0

    def _pre(self, module, args):
        if self.depth == 0:
            _sync(self.device)
            self._start = (time.perf_counter(), time.process_time())
        self.depth += 1

    def _post(self, module, args, output):
        self.depth -= 1
        if self.depth == 0:
            _sync(self.device)
            self.wall += time.perf_counter() - self._start[0]
            self.cpu += time.process_time() - self._start[1]
            self.calls += 1

    def remove(self) -> None:
        for h in self.handles:
            h.remove()


def _proc_status_kb(key: str) -> Optional[int]:
    try:
        text = Path("/proc/self/status").read_text()
    except OSError:
        return None
    m = re.search(rf"^{key}:\s+(\d+)\s*kB", text, flags=re.M)
    return int(m.group(1)) if m else None


_LIBC: Any = None


def malloc_trim() -> bool:
    """Hand the C heap's free memory back to the OS (glibc ``malloc_trim(0)``); False where unavailable."""
    global _LIBC
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim  # noqa: B018 (raises AttributeError on non-glibc)
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC is False:
        return False
    _LIBC.malloc_trim(0)
    return True


# A malloc interposer (LD_PRELOAD into the worker processes) counting the bytes of live C-heap blocks and their
# peak: on CPU the analogue of torch.cuda.max_memory_allocated (torch's CPU allocator uses posix_memalign), blind to
# what the resident set also holds (freed-but-cached heap, fragmentation).
MALLOC_SHIM_SOURCE = r"""
#define _GNU_SOURCE
#include <errno.h>
#include <malloc.h>
#include <stdatomic.h>
#include <stddef.h>
#include <unistd.h>
extern void *__libc_malloc(size_t);
extern void __libc_free(void *);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void *__libc_memalign(size_t, size_t);
static atomic_long live_bytes = 0, peak_bytes = 0;
static inline void track_alloc(void *p) {
    if (!p) return;
    long s = (long)malloc_usable_size(p);
    long now = atomic_fetch_add_explicit(&live_bytes, s, memory_order_relaxed) + s;
    long old = atomic_load_explicit(&peak_bytes, memory_order_relaxed);
    while (now > old && !atomic_compare_exchange_weak_explicit(&peak_bytes, &old, now, memory_order_relaxed,
                                                               memory_order_relaxed)) {
    }
}
static inline void track_free(void *p) {
    if (p) atomic_fetch_sub_explicit(&live_bytes, (long)malloc_usable_size(p), memory_order_relaxed);
}
void *malloc(size_t n) { void *p = __libc_malloc(n); track_alloc(p); return p; }
void free(void *p) { track_free(p); __libc_free(p); }
void *calloc(size_t a, size_t b) { void *p = __libc_calloc(a, b); track_alloc(p); return p; }
void *realloc(void *q, size_t n) {
    long before = q ? (long)malloc_usable_size(q) : 0;
    void *p = __libc_realloc(q, n);
    if (p) { atomic_fetch_sub_explicit(&live_bytes, before, memory_order_relaxed); track_alloc(p); }
    else if (q && n == 0) atomic_fetch_sub_explicit(&live_bytes, before, memory_order_relaxed);
    return p;
}
void *memalign(size_t a, size_t n) { void *p = __libc_memalign(a, n); track_alloc(p); return p; }
void *aligned_alloc(size_t a, size_t n) { return memalign(a, n); }
int posix_memalign(void **out, size_t a, size_t n) {
    if (a < sizeof(void *) || (a & (a - 1))) return EINVAL;
    void *p = __libc_memalign(a, n);
    if (!p) return ENOMEM;
    track_alloc(p);
    *out = p;
    return 0;
}
void *valloc(size_t n) { return memalign((size_t)sysconf(_SC_PAGESIZE), n); }
void *pvalloc(size_t n) {
    size_t page = (size_t)sysconf(_SC_PAGESIZE);
    return memalign(page, (n + page - 1) / page * page);
}
long rgbb_live_bytes(void) { return atomic_load(&live_bytes); }
long rgbb_peak_bytes(void) { return atomic_load(&peak_bytes); }
void rgbb_reset_peak(void) { atomic_store(&peak_bytes, atomic_load(&live_bytes)); }
"""
MALLOC_SHIM_ENV = "RGBB_MALLOC_SHIM"


def build_malloc_shim(cache_dir: Optional[Path] = None) -> Optional[Path]:
    """Compile :data:`MALLOC_SHIM_SOURCE` once (Linux + glibc + a C compiler); the .so path, or None."""
    import hashlib
    import shutil

    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    digest = hashlib.sha256(MALLOC_SHIM_SOURCE.encode()).hexdigest()[:12]
    cache = Path(cache_dir or Path(tempfile.gettempdir()) / "spatiallm_rgbb_bench")
    so = cache / f"malloc_peak_{digest}.so"
    if so.is_file():
        return so
    cache.mkdir(parents=True, exist_ok=True)
    src = cache / f"malloc_peak_{digest}.c"
    src.write_text(MALLOC_SHIM_SOURCE)
    tmp = so.with_suffix(f".{os.getpid()}.tmp")
    proc = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(tmp), str(src)], capture_output=True, text=True)
    if proc.returncode != 0:
        return None
    tmp.replace(so)
    return so


class MallocCounter:
    """The interposer loaded in this process (see :data:`MALLOC_SHIM_SOURCE`), or ``available = False``."""

    def __init__(self) -> None:
        self.lib = None
        path = os.environ.get(MALLOC_SHIM_ENV)
        if not path or path not in os.environ.get("LD_PRELOAD", ""):
            return
        import ctypes

        try:
            lib = ctypes.CDLL(path)
        except OSError:
            return
        lib.rgbb_live_bytes.restype = ctypes.c_long
        lib.rgbb_peak_bytes.restype = ctypes.c_long
        before = lib.rgbb_live_bytes()
        probe = torch.empty(1 << 20, dtype=torch.uint8)  # 1 MiB through torch's CPU allocator
        seen = lib.rgbb_live_bytes() - before
        del probe
        if seen >= 1 << 20:  # it really interposes torch's allocations
            self.lib = lib

    @property
    def available(self) -> bool:
        return self.lib is not None

    def reset(self) -> int:
        self.lib.rgbb_reset_peak()
        return int(self.lib.rgbb_live_bytes())

    def peak(self) -> int:
        return int(self.lib.rgbb_peak_bytes())

    def live(self) -> int:
        return int(self.lib.rgbb_live_bytes())


class PeakMemory:
    """Peak memory of one run above its starting level.

    CUDA: ``max_memory_allocated`` after ``reset_peak_memory_stats``. CPU: the peak of live C-heap bytes counted
    by the malloc interposer (:class:`MallocCounter`, when the worker runs with it), and in any case the
    resident-set high-water mark (Linux: reset by writing 5 to ``/proc/self/clear_refs`` after ``gc.collect`` and
    glibc ``malloc_trim(0)``; else a 1 ms sampling thread), which also counts freed-but-cached heap.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.counter = MallocCounter() if device.type != "cuda" else None
        self.rss_method = self._rss_method()
        if device.type == "cuda":
            self.method = "cuda.max_memory_allocated"
        elif self.counter.available:
            self.method = "malloc_live_bytes"
        else:
            self.method = self.rss_method
        self._sampler: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._sampled = 0
        self._base: Dict[str, int] = {}

    @staticmethod
    def _rss_method() -> str:
        if _proc_status_kb("VmHWM") is None:
            return "unavailable"
        try:
            Path("/proc/self/clear_refs").write_text("5")
            return "rss_hwm_clear_refs"
        except OSError:
            return "rss_sampling_1ms"

    @staticmethod
    def rss() -> int:
        kb = _proc_status_kb("VmRSS")
        return 0 if kb is None else kb * 1024

    def current(self) -> int:
        """Bytes held now by the primary method."""
        if self.device.type == "cuda":
            return int(torch.cuda.memory_allocated(self.device))
        return self.counter.live() if self.counter.available else self.rss()

    def start(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = {"primary": self.current()}
            return
        malloc_trim()
        if self.rss_method == "rss_hwm_clear_refs":
            Path("/proc/self/clear_refs").write_text("5")
        elif self.rss_method == "rss_sampling_1ms":
            self._stop.clear()
            self._sampled = self.rss()

            def sample():
                while not self._stop.is_set():
                    self._sampled = max(self._sampled, self.rss())
                    time.sleep(0.001)

            self._sampler = threading.Thread(target=sample, daemon=True)
            self._sampler.start()
        self._base = {"rss": self.rss()}
        self._base["primary"] = self.counter.reset() if self.counter.available else self._base["rss"]

    def _rss_peak(self) -> Optional[int]:
        if self.rss_method == "rss_hwm_clear_refs":
            return _proc_status_kb("VmHWM") * 1024
        if self.rss_method == "rss_sampling_1ms":
            self._stop.set()
            self._sampler.join()
            return max(self._sampled, self.rss())
        return None

    def stop(self) -> Dict[str, Optional[int]]:
        """Peak deltas of the run: ``delta`` (primary method) and ``rss_delta`` (resident set; None on CUDA)."""
        if self.device.type == "cuda":
            return {"delta": int(torch.cuda.max_memory_allocated(self.device)) - self._base["primary"], "rss_delta": None}
        rss_peak = self._rss_peak()
        rss_delta = None if rss_peak is None else max(0, rss_peak - self._base["rss"])
        delta = max(0, self.counter.peak() - self._base["primary"]) if self.counter.available else rss_delta
        return {"delta": delta, "rss_delta": rss_delta}

    def retained(self) -> Optional[int]:
        """What the primary method holds now beyond the level at :meth:`start`."""
        if self.device.type != "cuda":
            malloc_trim()
        return self.current() - self._base["primary"]


def state_bytes(model: torch.nn.Module) -> int:
    """Bytes of the model's parameters and buffers (shared storage counted once)."""
    seen, total = set(), 0
    for t in list(model.parameters()) + list(model.buffers()):
        key = (t.data_ptr(), t.numel())
        if key not in seen:
            seen.add(key)
            total += t.numel() * t.element_size()
    return total


@dataclass
class Sample:
    """One timed run (see the module docstring for the fields' meaning)."""

    wall_s: float
    cpu_s: float
    encoder_wall_s: float
    encoder_cpu_s: float
    encoder_calls: int
    filtered_calls: int
    peak_delta_bytes: Optional[int]
    peak_bytes: Optional[int]
    state_bytes: int
    rss_peak_delta_bytes: Optional[int]
    retained_bytes: Optional[int]


def measure(fn: Callable[[], None], model, timer: EncoderTimer, memory: PeakMemory, switcher: VariantSwitcher) -> Sample:
    """Run ``fn`` once and measure it."""
    device = timer.device
    gc.collect()
    calls0 = switcher.calls()
    timer.reset()
    _sync(device)
    memory.start()
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    _sync(device)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    peaks = memory.stop()
    gc.collect()
    retained = memory.retained()
    calls1 = switcher.calls()
    sb = state_bytes(model)
    delta = peaks["delta"]
    return Sample(
        wall_s=wall,
        cpu_s=cpu,
        encoder_wall_s=timer.wall,
        encoder_cpu_s=timer.cpu,
        encoder_calls=timer.calls,
        filtered_calls=calls1["filtered"] - calls0["filtered"],
        peak_delta_bytes=delta,
        peak_bytes=None if delta is None else sb + delta,
        state_bytes=sb,
        rss_peak_delta_bytes=peaks["rss_delta"],
        retained_bytes=retained,
    )


def operation(op: str, model, inp: BenchInput, variant: str, device: torch.device) -> Callable[[], None]:
    """The callable of ``op`` for ``variant`` (unwrapped runs get the host's 9 columns, wrapped ones all 12)."""
    cols = 9 if variant == "unwrapped" else 12
    clouds = inp.rows[None, :, :cols].to(device)
    if op == "prefill":
        ids = inp.prompt_ids[None].to(device)

        def run() -> None:
            model.eval()
            with torch.no_grad():
                model(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=clouds, use_cache=True,
                      logits_to_keep=1)

        return run
    if op in ("train_frozen", "train_full"):
        ids = torch.cat([inp.prompt_ids, inp.answer_ids])[None].to(device)
        labels = ids.clone()
        labels[:, : inp.prompt_ids.numel()] = -100
        frozen = op == "train_frozen"

        def run() -> None:
            model.train()
            model.point_backbone.requires_grad_(not frozen)
            model.zero_grad(set_to_none=True)
            out = model(input_ids=ids, attention_mask=torch.ones_like(ids), point_clouds=clouds, labels=labels)
            out.loss.backward()
            del out
            model.zero_grad(set_to_none=True)
            model.point_backbone.requires_grad_(True)
            model.eval()

        return run
    raise ValueError(f"op must be one of {OPS}, got {op!r}")


# ---------------------------------------------------------------------------------------------- statistics
def spread(values: Sequence[float]) -> Dict[str, Any]:
    """Median, quartiles (linear interpolation), min, max and count of ``values`` (NaN-free)."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return {"median": None, "q1": None, "q3": None, "min": None, "max": None, "n": 0}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "min": float(v.min()), "max": float(v.max()),
            "n": int(v.size)}


RATIO_FIELDS = ("wall_s", "cpu_s", "encoder_wall_s", "encoder_cpu_s", "peak_bytes", "peak_delta_bytes",
                "rss_peak_delta_bytes")


def paired_ratios(repeats: Sequence[Dict[str, Dict[str, Any]]], variant: str, key: str) -> List[Optional[float]]:
    """Per repeat i: ``repeats[i][variant][key] / repeats[i]["unwrapped"][key]`` (None where undefined)."""
    out = []
    for r in repeats:
        a, b = r[variant].get(key), r["unwrapped"].get(key)
        out.append(None if a is None or not b else float(a) / float(b))
    return out


def summarize_ratios(repeats: Sequence[Dict[str, Dict[str, Any]]], variants: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """For each wrapped variant and field of :data:`RATIO_FIELDS`: :func:`spread` of the paired ratios."""
    return {v: {k: spread(paired_ratios(repeats, v, k)) for k in RATIO_FIELDS} for v in variants if v != "unwrapped"}


def prototype_agreement(exact: Sequence[Tuple[torch.Tensor, torch.Tensor]],
                        other: Sequence[Tuple[torch.Tensor, torch.Tensor]]) -> Dict[str, Any]:
    """Cosine similarity and max |difference| of prototypes of the same scenes (present groups only)."""
    cos, dev = [], 0.0
    for (pe, present), (po, _) in zip(exact, other):
        for k in torch.nonzero(present).flatten().tolist():
            cos.append(float(torch.nn.functional.cosine_similarity(pe[k], po[k], dim=0)))
            dev = max(dev, float((pe[k] - po[k]).abs().max()))
    return {"cosine_min": min(cos) if cos else None, "cosine_per_group": cos, "max_abs_diff": dev}


def cross_group_cosine(exact: Sequence[Tuple[torch.Tensor, torch.Tensor]]) -> Optional[float]:
    """Largest cosine between the exact prototypes of two *different* groups of one scene.

    The scale against which a prototype cosine means something: with random encoder weights all tokens share a
    large common direction, so even different groups' prototypes can be close.
    """
    best = None
    for pe, present in exact:
        idx = torch.nonzero(present).flatten().tolist()
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                c = float(torch.nn.functional.cosine_similarity(pe[idx[a]], pe[idx[b]], dim=0))
                best = c if best is None else max(best, c)
    return best


# --------------------------------------------------------------------------------------------------- worker
def parse_plan(spec: str) -> Dict[str, List[int]]:
    """``"prefill=10000,50000;train_frozen=50000"`` -> ``{"prefill": [10000, 50000], "train_frozen": [50000]}``.

    An empty spec is an empty plan (the case is skipped). Raises ValueError on unknown ops or point counts < 64.
    """
    plan: Dict[str, List[int]] = {}
    for part in [x.strip() for x in spec.split(";") if x.strip()]:
        op, sep, pts = part.partition("=")
        op = op.strip()
        if not sep or op not in OPS:
            raise ValueError(f"plan entry {part!r}: expected '<op>=<N>,<N>...' with op in {list(OPS)}")
        counts = [int(float(x)) for x in pts.split(",") if x.strip()]
        if not counts or min(counts) < 64:
            raise ValueError(f"plan entry {part!r}: expected point counts >= 64")
        plan[op] = counts
    return plan


def default_variants(host: str, budgets: Sequence[int], separate: bool = True, nograd: bool = True,
                     codefrozen: bool = False) -> Dict[str, List[str]]:
    """Variants per op: prefill unwrapped/auto(/separate)/approx@B; training unwrapped/auto (+nograd when the
    encoder trains, +codefrozen when it is frozen)."""
    prefill = ["unwrapped", "auto"] + (["separate"] if separate else []) + [approx_variant(b) for b in budgets]
    return {"prefill": prefill, "train_frozen": ["unwrapped", "auto"] + (["codefrozen"] if codefrozen else []),
            "train_full": ["unwrapped", "auto"] + (["nograd"] if nograd else [])}


def _run_sequence(model, inp: BenchInput, op: str, variants: Sequence[str], repeats: int, warmup: int,
                  timer: EncoderTimer, memory: PeakMemory, switcher: VariantSwitcher, dev: torch.device):
    """Interleaved runs of ``variants`` (ABBA order over repeats); returns (kept repeats, prototypes per variant)."""
    fns = {v: operation(op, model, inp, v, dev) for v in variants}
    kept: List[Dict[str, Dict[str, Any]]] = []
    protos: Dict[str, List] = {v: [] for v in variants}
    for r in range(warmup + repeats):
        order = list(variants) if r % 2 == 0 else list(variants)[::-1]
        rep = {}
        for v in order:
            switcher.set(v)
            switcher.capture.items = []
            rep[v] = asdict(measure(fns[v], model, timer, memory, switcher))
            if r >= warmup:
                protos[v].extend(switcher.capture.items)
        switcher.set("unwrapped")
        if r >= warmup:
            kept.append(rep)
    return kept, protos


def run_case(host: str, encoder: str, plan: Dict[str, List[int]], repeats: int, warmup: int = 0,
             variants: Optional[Dict[str, List[str]]] = None, budgets: Sequence[int] = (4096,),
             case_warmup: bool = True, threads: int = 1, device: str = "cpu", scene_seed: int = DEFAULT_SCENE_SEED,
             log: Callable[[str], None] = print, seed: int = 0, vocab_size: Optional[int] = None) -> Dict[str, Any]:
    """Benchmark one (host, encoder): build the host once, then every (point count, op) of ``plan``.

    Args:
        plan: op -> point counts (see :func:`parse_plan`).
        repeats: measured repeats per (point count, op); within a repeat every variant runs once, the order
            reversed on odd repeats (ABBA).
        warmup: discarded repeats before the first op of each point count (a new input size touches new memory).
        variants: op -> variant names (default :func:`default_variants` with ``budgets``); "unwrapped" is added.
        case_warmup: first run every prefill variant once on the smallest input (discarded).
        vocab_size: see :func:`build_host` (None: the reference tokenizer's).
    Returns:
        dict with ``host``, ``encoder``, ``threads``, ``memory_method``, ``inputs`` and ``rows``: one per (N, op)
        with the raw ``repeats`` [{variant: Sample dict}], ``ratios`` (paired-ratio summaries per variant and
        field), ``prototypes`` (agreement of each non-default variant with ``auto``), ``floor`` = 1 + f.
    """
    torch.set_num_threads(int(threads))
    dev = torch.device(device)
    variants = {op: list(v) for op, v in (variants or default_variants(host, budgets)).items()}
    for op, names in variants.items():
        for name in names:
            check_variant(name)
        if "unwrapped" not in names:
            names.insert(0, "unwrapped")
    t0 = time.perf_counter()
    model, tokenizer = build_host(host, encoder, seed=seed, vocab_size=vocab_size)
    model.to(dev)
    log(f"[{host}/{encoder}] built in {time.perf_counter() - t0:.1f} s "
        f"({sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters)")
    timer = EncoderTimer(model.point_backbone, dev)
    memory = PeakMemory(dev)
    switcher = VariantSwitcher(model, seed=seed)
    points = sorted({n for op in plan for n in plan[op]})
    inputs = {n: make_input(n, tokenizer, scene_seed=scene_seed) for n in points}
    if case_warmup and points:
        t1 = time.perf_counter()
        _run_sequence(model, inputs[points[0]], "prefill", variants["prefill"], 0, 1, timer, memory, switcher, dev)
        log(f"[{host}/{encoder}] case warm-up (prefill, N={points[0]}, every variant once): "
            f"{time.perf_counter() - t1:.0f} s")
    rows = []
    for n in points:
        inp = inputs[n]
        for i, op in enumerate([o for o in OPS if n in plan.get(o, ())]):
            t1 = time.perf_counter()
            kept, protos = _run_sequence(model, inp, op, variants[op], repeats, warmup if i == 0 else 0, timer, memory,
                                         switcher, dev)
            row = {
                "n_points": n,
                "foreground_fraction": inp.foreground_fraction,
                "floor": 1.0 + inp.foreground_fraction,
                "op": op,
                "variants": variants[op],
                "repeats": kept,
                "ratios": summarize_ratios(kept, variants[op]),
                "prototypes": {},
                "seconds": time.perf_counter() - t1,
            }
            if protos.get("auto"):
                row["exact_cross_group_cosine_max"] = cross_group_cosine(protos["auto"])
                for v in variants[op]:
                    if v not in ("unwrapped", "auto") and protos.get(v):
                        row["prototypes"][v] = prototype_agreement(protos["auto"], protos[v])
            rows.append(row)
            r_auto = row["ratios"].get("auto", {})
            log(f"[{host}/{encoder}] N={n} {op}: {row['seconds']:.0f} s; auto: wall x{_fmt(r_auto.get('wall_s'))} "
                f"cpu x{_fmt(r_auto.get('cpu_s'))} encoder(cpu) x{_fmt(r_auto.get('encoder_cpu_s'))} "
                f"(floor {row['floor']:.3f}) peak x{_fmt(r_auto.get('peak_bytes'))}")
    timer.remove()
    return {"host": host, "encoder": encoder, "threads": int(threads), "memory_method": memory.method,
            "rss_method": memory.rss_method,
            "device": device, "vocab_size": int(model.config.vocab_size), "plan": plan, "variants": variants, "inputs": [inputs[n].describe() for n in points],
            "rows": rows, "seconds": time.perf_counter() - t0}


def _fmt(s: Optional[Dict[str, Any]]) -> str:
    if not s or s.get("median") is None:
        return "n/a"
    return f"{s['median']:.3f} [{s['q1']:.3f}-{s['q3']:.3f}]"


# ---------------------------------------------------------------------------------------------- machine
def machine_info(threads: int, device: str) -> Dict[str, Any]:
    """CPU model, cores, library versions, torch threads, device and load average."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import transformers

    info = {
        "cpu_model": cpu,
        "logical_cores": os.cpu_count(),
        "affinity_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "numpy": np.__version__,
        "torch_threads": int(threads),
        "device": device,
        "cuda_device": torch.cuda.get_device_name(0) if device.startswith("cuda") and torch.cuda.is_available() else None,
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        info["memory_total_gib"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return info


# ---------------------------------------------------------------------------------------------- targets
def evaluate_targets(results: Sequence[Dict[str, Any]], key: str = "cpu") -> List[Dict[str, Any]]:
    """The issue's targets over every measured row; ``key`` "wall" or "cpu" picks the timing basis.

    Encoder side exact: median encoder ratio (auto, prefill) <= 1.10 (1 + f). Approximate: encoder ratio
    (approx@B, prefill) <= 1.25 and prototype cosine >= 0.99. Prefill at SpatialLM1.1 scale, 50k points: <= 1.10.
    Training step, frozen encoder: <= 1.15. Peak memory at SpatialLM1.1 scale (peak_bytes, auto): <= 1.10.
    """
    t_field = "wall_s" if key == "wall" else "cpu_s"
    e_field = "encoder_wall_s" if key == "wall" else "encoder_cpu_s"
    out = []

    def add(name, where, s, limit, met=None, **extra):
        out.append({"target": name, **where, "basis": key, "value": s["median"], "iqr": [s["q1"], s["q3"]],
                    "range": [s["min"], s["max"]], "n": s["n"], "limit": limit,
                    "met": bool(s["median"] <= limit) if met is None else bool(met), **extra})

    for case in results:
        big = case["host"] == "spatiallm1.1"
        for row in case["rows"]:
            where = {"host": case["host"], "encoder": case["encoder"], "n_points": row["n_points"], "op": row["op"]}
            auto = row["ratios"].get("auto", {})
            if row["op"] == "prefill":
                if auto.get(e_field, {}).get("median") is not None:
                    add("encoder_exact_within_10pct_of_floor", where, auto[e_field], 1.10 * row["floor"],
                        floor=row["floor"], ratio_to_floor=auto[e_field]["median"] / row["floor"])
                for v in row["variants"]:
                    s = row["ratios"].get(v, {}).get(e_field, {})
                    if v.startswith(APPROX_PREFIX) and s.get("median") is not None:
                        cos = row["prototypes"].get(v, {}).get("cosine_min")
                        add("approx_encoder_le_1.25_cos_ge_0.99", {**where, "variant": v}, s, 1.25,
                            met=s["median"] <= 1.25 and cos is not None and cos >= 0.99, cosine_min=cos)
                if big and row["n_points"] == 50_000 and auto.get(t_field, {}).get("median") is not None:
                    share = float(np.median([r["unwrapped"][e_field] / r["unwrapped"][t_field] for r in row["repeats"]]))
                    add("prefill_spatiallm11_50k_le_1.10", where, auto[t_field], 1.10, encoder_share=share,
                        floor_from_encoder_share=1.0 + row["foreground_fraction"] * share)
            # the default, and the train_code_stem=False recipe where it was measured (reported as its own line)
            for v in ("auto", "codefrozen"):
                r = row["ratios"].get(v, {})
                vwhere = where if v == "auto" else {**where, "variant": v}
                if row["op"] == "train_frozen" and r.get(t_field, {}).get("median") is not None:
                    add("train_frozen_le_1.15", vwhere, r[t_field], 1.15)
                if big and key == "cpu" and r.get("peak_bytes", {}).get("median") is not None:
                    s = r["peak_bytes"]
                    out.append({"target": "peak_memory_spatiallm11_le_1.10", **vwhere, "basis": "peak_bytes",
                                "value": s["median"], "iqr": [s["q1"], s["q3"]], "range": [s["min"], s["max"]],
                                "n": s["n"], "limit": 1.10, "met": bool(s["median"] <= 1.10)})
    return out


# ---------------------------------------------------------------------------------------------------- plot
def plot(results: Sequence[Dict[str, Any]], path: Path, basis: str = "cpu") -> None:
    """PNG: median paired ratio (IQR bars) against point count, one panel per measured quantity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, e = ("cpu_s", "encoder_cpu_s") if basis == "cpu" else ("wall_s", "encoder_wall_s")
    panels = [(f"encoder side ({basis} time; prefill)", ("prefill",), e), (f"prefill forward ({basis} time)", ("prefill",), t),
              (f"train step, frozen encoder ({basis} time)", ("train_frozen",), t),
              (f"train step, trained encoder ({basis} time)", ("train_full",), t),
              ("peak memory (weights + peak activations)", OPS, "peak_bytes"), ("approximate prototypes", ("prefill",), None)]
    fig, axes = plt.subplots(2, 3, figsize=(16, 9))
    colors: Dict[str, str] = {}
    op_marker = {"prefill": "o", "train_frozen": "s", "train_full": "D"}
    for ax, (title, ops, fld) in zip(axes.flat, panels):
        for case in results:
            name = f"{case['host']}/{case['encoder']}"
            color = colors.setdefault(name, f"C{len(colors)}")
            for op in ops:
                rows = sorted((r for r in case["rows"] if r["op"] == op), key=lambda r: r["n_points"])
                if not rows:
                    continue
                variants = [v for v in rows[0]["variants"] if v != "unwrapped"]
                if fld == "peak_bytes":
                    variants = ["auto"]
                elif fld == t and op == "prefill":
                    variants = [v for v in variants if not v.startswith(APPROX_PREFIX)]
                for i, v in enumerate(variants):
                    xs, ys, lo, hi = [], [], [], []
                    for r in rows:
                        if fld is None:
                            agree = r["prototypes"].get(v)
                            if agree is None or not v.startswith(APPROX_PREFIX):
                                continue
                            xs.append(r["n_points"]), ys.append(agree["cosine_min"]), lo.append(0), hi.append(0)
                            continue
                        s = r["ratios"].get(v, {}).get(fld, {})
                        if s.get("median") is None:
                            continue
                        xs.append(r["n_points"]), ys.append(s["median"])
                        lo.append(s["median"] - s["q1"]), hi.append(s["q3"] - s["median"])
                    if not xs:
                        continue
                    ls = {"auto": "-", "separate": "--", "nograd": "-.", "codefrozen": "-."}.get(v, ":")
                    marker = op_marker[op] if fld == "peak_bytes" else {"auto": "o", "separate": "s", "nograd": "P", "codefrozen": "X"}.get(v, "^v<>"[i % 4])
                    label = f"{name} {op if fld == 'peak_bytes' else v}"
                    ax.errorbar(xs, ys, yerr=[lo, hi], ls=ls, marker=marker, color=color, capsize=3, ms=4, label=label)
                if fld == e:
                    ax.plot([r["n_points"] for r in rows], [r["floor"] for r in rows], color=color, lw=2, alpha=0.3,
                            label=f"{name} floor 1+f")
        if fld is None:
            ax.axhline(0.99, color="red", lw=0.8, ls="--", label="cosine 0.99")
            ax.set_ylabel("min prototype cosine to exact")
        else:
            ax.axhline(1.0, color="grey", lw=0.6)
            ax.set_ylabel("wrapped / unwrapped (median, IQR)")
        ax.set_title(title, fontsize=10)
        ax.set_xscale("log")
        ticks = sorted({r["n_points"] for case in results for r in case["rows"]})
        ax.set_xticks(ticks, [f"{n // 1000}k" if n >= 1000 else str(n) for n in ticks])
        ax.minorticks_off()
        ax.set_xlabel("points")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------- driver
@dataclass
class Plan:
    """What one invocation runs: per case (host, encoder) an op -> point counts plan and the run settings."""

    cases: List[Tuple[str, str]]
    plans: Dict[str, Dict[str, List[int]]]
    repeats: Dict[str, int]
    warmup: Dict[str, int]
    budgets: Dict[str, List[int]]
    separate: Dict[str, bool]
    nograd: Dict[str, bool]
    codefrozen: bool = False
    big_vocab: Optional[int] = None
    threads: int = 1
    device: str = "cpu"
    scene_seed: int = DEFAULT_SCENE_SEED
    case_warmup: bool = True

    def case_plan(self, host: str, encoder: str) -> Dict[str, List[int]]:
        """The most specific plan: ``host/encoder``, else ``host``."""
        return self.plans.get(f"{host}/{encoder}", self.plans.get(host, {}))


def _ints(text: str) -> List[int]:
    return [int(float(x)) for x in text.split(",") if x.strip()]


def _names(text: str, allowed: Sequence[str], what: str) -> List[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in names if x not in allowed]
    if bad or not names:
        raise SystemExit(f"--{what}: expected a comma list from {list(allowed)}, got {text!r}")
    return names


PLAN_HELP = (
    "KEY:SPEC with KEY a host ('tiny', 'spatiallm1.1') or host/encoder and SPEC 'op=N,N;op=N' (ops: "
    + ", ".join(OPS) + "); an empty SPEC skips the case; repeatable; default: "
    + "  ".join(f"{k}:{v}" for k, v in DEFAULT_PLANS.items())
)


def parse_args(argv: Optional[Sequence[str]] = None) -> Tuple[argparse.Namespace, Plan]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="minutes instead of tens of minutes: "
                   + "  ".join(f"{k}:{v or '(skip)'}" for k, v in QUICK_PLANS.items()) + "; 2 / 1 repeats")
    p.add_argument("--hosts", default=",".join(HOSTS))
    p.add_argument("--encoders", default=",".join(ENCODERS))
    p.add_argument("--plan", action="append", default=[], metavar="KEY:SPEC", help=PLAN_HELP)
    p.add_argument("--repeats", type=int, default=3, help="measured repeats per (N, op), tiny host (default 3)")
    p.add_argument("--big-repeats", type=int, default=2, help="the same, SpatialLM1.1 host (default 2)")
    p.add_argument("--warmup", type=int, default=1, help="discarded repeats before the first op of each point "
                   "count, tiny host (default 1)")
    p.add_argument("--big-warmup", type=int, default=0, help="the same, SpatialLM1.1 host (default 0; its runs are "
                   "long enough for first-touch costs to vanish in them)")
    p.add_argument("--no-case-warmup", action="store_true", help="skip the per-case warm-up (each prefill variant "
                   "once on the smallest input)")
    p.add_argument("--budgets", default=",".join(map(str, DEFAULT_BUDGETS["tiny"])),
                   help="prototype_point_budget values of the approximate variants approx@B, tiny host")
    p.add_argument("--big-budgets", default=",".join(map(str, DEFAULT_BUDGETS["spatiallm1.1"])),
                   help="the same, SpatialLM1.1 host")
    p.add_argument("--big-separate", action="store_true", help="also time 'separate' on the SpatialLM1.1 host")
    p.add_argument("--big-nograd", action="store_true", help="also time 'nograd' (train_full) on the SpatialLM1.1 host")
    p.add_argument("--no-codefrozen", action="store_true", help="skip the 'codefrozen' variant of train_frozen")
    p.add_argument("--big-vocab", type=int, default=None, help="vocabulary of the SpatialLM1.1 host's embedding and "
                   "LM head (Qwen2: 151936; default: the reference tokenizer's 600)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: on a shared CPU more "
                   "threads than free cores make runs several times slower and noisier)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--scene-seed", type=int, default=DEFAULT_SCENE_SEED)
    p.add_argument("--out", default=str(REPO / "docs" / "perf" / "overhead.json"))
    p.add_argument("--png", default=None, help="plot path (default: --out with .png)")
    p.add_argument("--note", default="", help="free text stored in the JSON (e.g. 'CPU shared with another job')")
    p.add_argument("--no-malloc-shim", action="store_true", help="CPU peak memory from the resident set only (default: "
                   "also compile and preload a malloc counter into the workers and report peak live bytes)")
    p.add_argument("--in-process", action="store_true", help="run the cases in this process (default: one fresh "
                   "worker process per (host, encoder))")
    p.add_argument("--replot", default=None, metavar="JSON", help="re-evaluate the targets of a finished run's JSON "
                   "(rewritten in place) and redraw its PNG and text summary next to it; runs nothing")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    hosts = _names(args.hosts, HOSTS, "hosts")
    encoders = _names(args.encoders, ENCODERS, "encoders")
    specs = dict(QUICK_PLANS if args.quick else DEFAULT_PLANS)
    for item in args.plan:
        key, sep, spec = item.partition(":")
        if not sep or key.split("/")[0] not in HOSTS or ("/" in key and key.split("/", 1)[1] not in ENCODERS):
            raise SystemExit(f"--plan: expected KEY:SPEC with KEY in {list(HOSTS)} or host/encoder, got {item!r}")
        specs[key] = spec
        if "/" not in key:  # a host-wide plan replaces that host's per-encoder defaults
            for k in [k for k in specs if k.startswith(key + "/") and k not in [i.partition(':')[0] for i in args.plan]]:
                del specs[k]
    try:
        plans = {k: parse_plan(v) for k, v in specs.items()}
    except ValueError as e:
        raise SystemExit(f"--plan: {e}") from None
    repeats = {"tiny": args.repeats, "spatiallm1.1": args.big_repeats}
    if args.quick:
        repeats = {"tiny": 2, "spatiallm1.1": 1}
    if min(repeats.values()) < 1 or min(args.warmup, args.big_warmup) < 0 or args.threads < 1:
        raise SystemExit("--repeats / --big-repeats must be >= 1, --warmup / --big-warmup >= 0, --threads >= 1")
    plan = Plan(
        cases=[(h, e) for h in hosts for e in encoders],
        plans=plans,
        repeats=repeats,
        warmup={"tiny": args.warmup, "spatiallm1.1": args.big_warmup},
        budgets={"tiny": _ints(args.budgets), "spatiallm1.1": _ints(args.big_budgets)},
        separate={"tiny": True, "spatiallm1.1": bool(args.big_separate)},
        nograd={"tiny": True, "spatiallm1.1": bool(args.big_nograd)},
        threads=args.threads, device=args.device, scene_seed=args.scene_seed, case_warmup=not args.no_case_warmup,
        codefrozen=not args.no_codefrozen, big_vocab=args.big_vocab,
    )
    return args, plan


def case_kwargs(plan: Plan, host: str, encoder: str) -> Dict[str, Any]:
    """The keyword arguments of :func:`run_case` for one case of ``plan`` (JSON-serializable)."""
    return dict(host=host, encoder=encoder, plan=plan.case_plan(host, encoder), repeats=plan.repeats[host],
                warmup=plan.warmup[host],
                variants=default_variants(host, plan.budgets[host], plan.separate[host], plan.nograd[host],
                                          plan.codefrozen),
                case_warmup=plan.case_warmup, threads=plan.threads, device=plan.device, scene_seed=plan.scene_seed,
                vocab_size=plan.big_vocab if host == "spatiallm1.1" else None)


def run_worker_subprocess(kwargs: Dict[str, Any], malloc_shim: Optional[Path] = None) -> Dict[str, Any]:
    """Run one case in a fresh Python process (thread environment set, the malloc counter preloaded if given)."""
    with tempfile.TemporaryDirectory(prefix="rgbb_overhead_") as tmp:
        out = Path(tmp) / "case.json"
        env = {**os.environ, "OMP_NUM_THREADS": str(kwargs["threads"]), "MKL_NUM_THREADS": str(kwargs["threads"]),
               "TOKENIZERS_PARALLELISM": "false"}
        if malloc_shim is not None:
            env["LD_PRELOAD"] = " ".join([str(malloc_shim), *([env["LD_PRELOAD"]] if env.get("LD_PRELOAD") else [])])
            env[MALLOC_SHIM_ENV] = str(malloc_shim)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(kwargs), "--worker-out", str(out)]
        proc = subprocess.run(cmd, env=env)
        if proc.returncode != 0 or not out.is_file():
            raise RuntimeError(f"benchmark worker for {kwargs['host']}/{kwargs['encoder']} failed (exit {proc.returncode})")
        return json.loads(out.read_text())


def run_plan(plan: Plan, in_process: bool = False, log: Callable[[str], None] = print,
             malloc_shim: bool = True) -> Dict[str, Any]:
    """Run every case of ``plan`` with a non-empty plan; returns the report dict (``command``/``note`` unset).

    ``malloc_shim``: on CPU, compile and preload the malloc counter into the workers (peak live bytes); without it
    (or in-process) peak memory falls back to the resident set.
    """
    t0 = time.perf_counter()
    machine = machine_info(plan.threads, plan.device)
    shim = build_malloc_shim() if malloc_shim and not in_process and plan.device == "cpu" else None
    machine["malloc_shim"] = str(shim) if shim else None
    if malloc_shim and shim is None and plan.device == "cpu" and not in_process:
        log("malloc counter unavailable (needs Linux, glibc and a C compiler): peak memory from the resident set")
    results = []
    for host, encoder in plan.cases:
        kwargs = case_kwargs(plan, host, encoder)
        if not kwargs["plan"]:
            log(f"[{host}/{encoder}] skipped (empty plan)")
            continue
        results.append(run_case(**kwargs, log=log) if in_process else run_worker_subprocess(kwargs, shim))
    machine["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return {
        "schema": SCHEMA,
        "machine": machine,
        "settings": {**asdict(plan), "in_process": bool(in_process)},
        "results": results,
        "targets": {"cpu": evaluate_targets(results, "cpu"), "wall": evaluate_targets(results, "wall")},
        "elapsed_s": time.perf_counter() - t0,
    }


def _fmt_bytes(n: Optional[float]) -> str:
    return "n/a" if n is None else f"{n / 2**20:.0f} MiB"


def summary_lines(report: Dict[str, Any]) -> List[str]:
    """Human-readable tables: median paired ratio [IQR] per case, row and variant, then the targets."""
    m = report["machine"]
    lines = [f"machine: {m['cpu_model']}, {m['logical_cores']} cores, torch {m['torch']}, {m['torch_threads']} "
             f"thread(s), device {m['device']}; load average {m.get('load_average_at_start')} -> "
             f"{m.get('load_average_at_end')}",
             f"{'host/encoder':<21}{'N':>7}{'f':>6}{'op':>13}{'variant':>13}  {'cpu':<21}{'wall':<21}"
             f"{'encoder cpu':<21}{'encoder wall':<21}{'peak':<21}{'unwrapped cpu / peak':<22}"]
    for case in report["results"]:
        for row in case["rows"]:
            u_cpu = float(np.median([r["unwrapped"]["cpu_s"] for r in row["repeats"]]))
            u_peak = np.median([r["unwrapped"]["peak_bytes"] or 0 for r in row["repeats"]])
            for v, s in row["ratios"].items():
                lines.append(f"{case['host'] + '/' + case['encoder']:<21}{row['n_points']:>7}"
                             f"{row['foreground_fraction']:>6.2f}{row['op']:>13}{v:>13}  {_fmt(s['cpu_s']):<21}"
                             f"{_fmt(s['wall_s']):<21}{_fmt(s['encoder_cpu_s']):<21}{_fmt(s['encoder_wall_s']):<21}"
                             f"{_fmt(s['peak_bytes']):<21}{u_cpu:.1f} s / {_fmt_bytes(u_peak)}")
            for v, agree in row["prototypes"].items():
                lines.append(f"{'':<47}prototypes {v}: cosine min {agree['cosine_min']:.5f}, max |diff| "
                             f"{agree['max_abs_diff']:.2e} (exact prototypes of different groups: cosine up to "
                             f"{row.get('exact_cross_group_cosine_max') or 0:.4f})")
    for basis, targets in report["targets"].items():
        lines.append("")
        lines.append(f"targets ({basis} basis): {sum(t['met'] for t in targets)}/{len(targets)} met")
        for t in targets:
            extra = f"  cosine {t['cosine_min']:.4f}" if t.get("cosine_min") is not None else ""
            extra += f"  = {t['ratio_to_floor']:.3f} x floor {t['floor']:.3f}" if "floor" in t else ""
            if "encoder_share" in t:
                extra += (f"  (encoder share of the unwrapped prefill {t['encoder_share']:.2f}: exact-mode floor "
                          f"1 + f x share = {t['floor_from_encoder_share']:.3f})")
            lines.append(f"  {'MET ' if t['met'] else 'MISS'} {t['target']:<37} {t['host']}/{t['encoder']} "
                         f"N={t['n_points']} {t['op']} {t.get('variant', '')}: {t['value']:.3f} "
                         f"[IQR {t['iqr'][0]:.3f}-{t['iqr'][1]:.3f}, n={t['n']}] (limit {t['limit']:.3f}){extra}")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    args, plan = parse_args(argv)
    if args.worker:
        kwargs = json.loads(args.worker)
        result = run_case(**kwargs, log=lambda m: print(m, flush=True))
        Path(args.worker_out).write_text(json.dumps(result))
        return 0
    if args.replot:
        src = Path(args.replot)
        report = json.loads(src.read_text())
        report["targets"] = {"cpu": evaluate_targets(report["results"], "cpu"),
                             "wall": evaluate_targets(report["results"], "wall")}
        src.write_text(json.dumps(report, indent=1))
        plot(report["results"], src.with_suffix(".png"))
        lines = summary_lines(report)
        src.with_suffix(".txt").write_text("\n".join([report.get("command", ""), report.get("note", ""), *lines]) + "\n")
        print("\n".join(lines))
        return 0
    report = run_plan(plan, in_process=args.in_process, log=lambda m: print(m, flush=True),
                      malloc_shim=not args.no_malloc_shim)
    report["command"] = " ".join(["python", "benchmarks/overhead.py", *(sys.argv[1:] if argv is None else list(argv))])
    report["note"] = args.note
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    png = Path(args.png) if args.png else out.with_suffix(".png")
    plot(report["results"], png)
    lines = summary_lines(report)
    out.with_suffix(".txt").write_text("\n".join([report["command"], report["note"], *lines]) + "\n")
    print("\n".join(lines))
    print(f"\nwrote {out}, {png} and {out.with_suffix('.txt')} in {report['elapsed_s'] / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
