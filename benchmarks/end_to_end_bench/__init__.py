"""The modules of ``benchmarks/end_to_end.py`` (issue 21: the cost a user feels), one job each.

:mod:`.driver` turns the command line into units (one inference token count, one training recipe, one
``spatiallm-rgbb infer`` run) and runs them in one worker process per encoder (:mod:`.units`), which appends each
finished unit to a partial JSONL file; :mod:`.infer` times forced-length greedy ``generate`` wrapped against
unwrapped, :mod:`.train` the stock Trainer step per recipe, :mod:`.cli` the infer command; :mod:`.clock` is the
CPU / CUDA-event clock and the encoder's timer; :mod:`.report` assembles the issue's JSON keys, the goals and the
tables. The host builders, inputs, variant switching, peak-memory measurement and statistics are the overhead
benchmark's (``benchmarks/overhead_bench``), imported, not copied.
"""

from .clock import Clock, EncoderClock
from .constants import DEFAULT_EXTRA_VARIANTS, DEFAULT_TOKENS, GOALS, QWEN2_VOCAB, RECIPES, SCHEMA
from .driver import main, parse_args, plan_units
from .report import assemble, evaluate_goals, extrapolate, latest_results, same_decode, summary_lines, table_lines
from .units import read_lines, run_units, unit_id

__all__ = [
    "Clock", "DEFAULT_EXTRA_VARIANTS", "DEFAULT_TOKENS", "EncoderClock", "GOALS", "QWEN2_VOCAB", "RECIPES", "SCHEMA",
    "assemble", "evaluate_goals", "extrapolate", "latest_results", "main", "parse_args", "plan_units", "read_lines", "run_units",
    "same_decode", "summary_lines", "table_lines", "unit_id",
]
