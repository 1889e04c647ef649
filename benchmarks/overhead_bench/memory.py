"""Peak-memory measurement: a malloc interposer counting live C-heap bytes (the CPU analogue of
``torch.cuda.max_memory_allocated``), the resident-set high-water mark, CUDA's allocator, and the model's state."""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Dict, Optional

import torch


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
