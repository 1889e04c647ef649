"""The cost a user feels (issue 21): per-scene inference end to end and the training step in SpatialLM's three
recipes, wrapped against unwrapped, at SpatialLM1.1 widths (random weights, nothing downloaded).

- Inference: greedy ``generate`` of a forced answer length (EOS suppressed, ``min_new_tokens = max_new_tokens``)
  on a synthetic scene of ``--points`` points, the same model object unwrapped and wrapped with the plugin's
  defaults, paired and interleaved (ABBA) repeats; the time to each forced length, peak memory, the encoder's share
  e of the unwrapped time and the floor 1 + f * e of the same measurement. Sonata and Utonia.
- ``spatiallm-rgbb infer`` on a folder of scenes: the real command in this process, per-scene time with the model
  load reported apart.
- Training: the stock ``transformers.Trainer`` step (forward, loss, backward, clipping, AdamW, zero_grad) in
  ``full``, ``freeze_point_tower`` and ``train_proj_only`` (``spatiallm_rgbb.train.apply_freezing``), step-time
  and peak-memory ratios, trainable plugin parameters, and the cheaper exact paths as extra rows.
- ``--device cuda``: CUDA events, ``torch.cuda.max_memory_allocated``, the LLM in bf16 (inference) and bf16
  autocast (training).

Run ``python benchmarks/end_to_end.py --help``; see benchmarks/README.md. The code lives in
``benchmarks/end_to_end_bench/`` and reuses ``benchmarks/overhead_bench/``.
"""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:  # run as a script or loaded from its path: find the packages beside it
    sys.path.insert(0, _HERE)

from end_to_end_bench import *  # noqa: E402,F401,F403
from end_to_end_bench import __all__, main  # noqa: E402,F401

if __name__ == "__main__":
    sys.exit(main())
