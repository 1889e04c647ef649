"""Names and defaults of the overhead benchmark: hosts, encoders, operations, variants, plans, paths."""

from __future__ import annotations

from pathlib import Path

SCHEMA = "spatiallm_rgbb.benchmarks.overhead/1"
HOSTS = ("tiny", "spatiallm1.1")
ENCODERS = ("sonata", "utonia")
OPS = ("prefill", "train_frozen", "train_full")
EXACT_VARIANTS = ("unwrapped", "auto", "separate", "nograd", "protograd", "codefrozen", "codetrained")
APPROX_PREFIX = "approx@"  # "approx@4096": prototype_point_budget=4096
DEFAULT_POINTS = (10_000, 50_000, 100_000)
DEFAULT_SCENE_SEED = 6  # synth scene with foreground fraction ~0.63-0.67 (2 rooms, 33 m^2)
NUM_BINS = 1280
REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "overhead.py"  # the entry point; the worker processes run it with --worker
DESCRIPTION = "Wrapped vs unwrapped overhead of the RGBB adapter (issue 6), measured in one process on the same inputs."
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
