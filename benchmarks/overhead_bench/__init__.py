"""The modules of ``benchmarks/overhead.py`` (wrapped vs unwrapped overhead of the RGBB adapter), one job each.

Data flow: :mod:`.driver` parses the command line into a :class:`~.driver.Plan` and starts one worker process per
(host, encoder); the worker runs :func:`.cases.run_case`, which builds the host (:mod:`.variants`), the inputs
(:mod:`.inputs`) and times every variant interleaved (:mod:`.timing`, :mod:`.memory`); :mod:`.stats` turns the
repeats into paired ratios, :mod:`.targets` checks them against the issue's limits and :mod:`.report` writes the
PNG and the text summary. :mod:`.constants` holds the names and defaults.
"""

from .cases import default_variants, parse_plan, run_case
from .constants import (
    APPROX_PREFIX,
    DEFAULT_BUDGETS,
    DEFAULT_PLANS,
    DEFAULT_POINTS,
    DEFAULT_SCENE_SEED,
    ENCODERS,
    EXACT_VARIANTS,
    HOSTS,
    NUM_BINS,
    OPS,
    QUICK_PLANS,
    REPO,
    SCHEMA,
)
from .driver import Plan, case_kwargs, main, parse_args, run_plan, run_worker_subprocess
from .inputs import BenchInput, make_input
from .memory import MALLOC_SHIM_ENV, MALLOC_SHIM_SOURCE, MallocCounter, PeakMemory, build_malloc_shim, malloc_trim, state_bytes
from .report import machine_info, plot, summary_lines
from .stats import RATIO_FIELDS, cross_group_cosine, format_spread, paired_ratios, prototype_agreement, spread, summarize_ratios
from .targets import evaluate_targets
from .timing import EncoderTimer, Sample, measure, operation
from .variants import PrototypeCapture, VariantSwitcher, approx_variant, build_host, check_variant, variant_config

__all__ = [
    "APPROX_PREFIX", "BenchInput", "DEFAULT_BUDGETS", "DEFAULT_PLANS", "DEFAULT_POINTS", "DEFAULT_SCENE_SEED",
    "ENCODERS", "EXACT_VARIANTS", "EncoderTimer", "HOSTS", "MALLOC_SHIM_ENV", "MALLOC_SHIM_SOURCE", "MallocCounter",
    "NUM_BINS", "OPS", "PeakMemory", "Plan", "PrototypeCapture", "QUICK_PLANS", "RATIO_FIELDS", "REPO", "SCHEMA",
    "Sample", "VariantSwitcher", "approx_variant", "build_host", "build_malloc_shim", "case_kwargs", "check_variant",
    "cross_group_cosine", "default_variants", "evaluate_targets", "format_spread", "machine_info", "main", "make_input",
    "malloc_trim", "measure", "operation", "paired_ratios", "parse_args", "parse_plan", "plot", "prototype_agreement",
    "run_case", "run_plan", "run_worker_subprocess", "spread", "state_bytes", "summarize_ratios", "summary_lines",
    "variant_config",
]
