"""Names and defaults of the end-to-end benchmark (issue 21)."""

from __future__ import annotations

from pathlib import Path

SCHEMA = "spatiallm_rgbb.benchmarks.end_to_end/1"
REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "end_to_end.py"  # the entry point; worker processes run it with --worker
DESCRIPTION = ("The cost a user feels (issue 21): per-scene inference end to end (prefill + a forced-length greedy "
               "decode) and the stock Trainer step in SpatialLM's three recipes, wrapped against unwrapped.")
SIZES = ("tiny", "spatiallm1.1")
ENCODERS = ("sonata", "utonia")
#: SpatialLM's three fine-tuning recipes (spatiallm_rgbb.train.freezing.FREEZING_RECIPES keys)
RECIPES = ("full", "freeze_point_tower", "train_proj_only")
#: Qwen2-0.5B's vocabulary: the embedding / LM head a SpatialLM1.1 user runs (the reference tokenizer has 600)
QWEN2_VOCAB = 151_936
DEFAULT_TOKENS = (600, 1500)
DEFAULT_POINTS = 50_000
#: training variants beside "unwrapped" and "auto" (the defaults) per recipe: the other exact paths of the issue.
#: "protograd": prototype_grad="auto" (the filtered passes with autograd while the encoder trains: the default
#: before "never"); "codetrained": train_code_stem=True (the code columns trained through the frozen encoder: the
#: default before train_code_stem="auto", which keeps them fixed beside a frozen encoder)
DEFAULT_EXTRA_VARIANTS = {"full": ("protograd",), "freeze_point_tower": ("codetrained",),
                          "train_proj_only": ("codetrained",)}
#: the issue's goals (item 3): CPU ratios against their floor 1 + f * e, GPU ratios absolute
GOALS = {
    "cpu": {"infer_within_floor": 1.05, "step_within_floor": 1.05, "peak": 1.10},
    "cuda": {"infer_600": 1.03, "step": 1.10, "peak": 1.10},
}
