"""The synthetic ablation benchmark (paper Tables 4 and 5 at CPU scale) in one command.

Procedural scenes (:mod:`spatiallm_rgbb.synth`) -> the tiny reference host trained per variant with the stock
``transformers.Trainer`` (one data set, seed list and budget for all) -> greedy decoding -> SpatialLM-protocol
evaluation -> JSON + Markdown + PNG report.

>>> from spatiallm_rgbb.bench import BenchConfig, run_bench
>>> bench = run_bench(BenchConfig.quick("out/bench_quick"))      # or: spatiallm-rgbb bench --quick

Modules: :mod:`.variants` (what each row changes), :mod:`.naive_fusion` (the post-encoder fusion baseline),
:mod:`.config` (every shared knob, presets), :mod:`.run` (train / infer / evaluate per variant and seed),
:mod:`.metrics` (the columns), :mod:`.report` (tables, plots, seed-spread checks), :mod:`.command` (the CLI).
"""

from typing import TYPE_CHECKING

from ..lazy_exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {
    "BenchConfig": ".config", "NaiveFusion": ".naive_fusion", "attach_naive_fusion": ".naive_fusion",
    **{n: ".variants" for n in ("VARIANTS", "Control", "Variant", "default_controls", "get_variants")},
})

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from .config import BenchConfig
    from .naive_fusion import NaiveFusion, attach_naive_fusion
    from .variants import VARIANTS, Control, Variant, default_controls, get_variants


def run_bench(cfg, log=print, report=True, command=None):
    """Run the benchmark; see :func:`spatiallm_rgbb.bench.run.run_bench`."""
    from .run import run_bench as _run

    return _run(cfg, log=log, report=report, command=command)


__all__ = [
    "VARIANTS", "BenchConfig", "Control", "NaiveFusion", "Variant", "attach_naive_fusion", "default_controls",
    "get_variants", "run_bench",
]
