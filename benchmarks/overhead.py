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

Run ``python benchmarks/overhead.py --help``; see benchmarks/README.md. The code lives in the
``benchmarks/overhead_bench/`` package (one module per job: inputs, variants, timing, memory, stats, cases,
targets, report, driver); this script is its entry point and re-exports its names.
"""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # run as a script or loaded from its path: find the package beside it
    sys.path.insert(0, _HERE)

from overhead_bench import *  # noqa: E402,F401,F403 (the script's namespace is the package's, as before the split)
from overhead_bench import __all__, main  # noqa: E402,F401

if __name__ == "__main__":
    sys.exit(main())
