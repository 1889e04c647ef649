#!/usr/bin/env python
"""Check spatiallm_rgbb on the REAL SpatialLM classes (not the project's look-alikes).

Run it in your own SpatialLM environment (spatiallm importable, or its source tree given with --spatiallm-src;
spconv, torch_scatter, timm, addict installed; spatiallm_rgbb installed)::

    python benchmarks/check_real_spatiallm.py [--spatiallm-src PATH] [--device auto|cpu|cuda] [--json out.json]

It builds SpatialLM's own ``SpatialLMQwenForCausalLM`` (spatiallm/model/spatiallm_qwen.py) with its own Sonata
encoder from a TINY config (Qwen2 hidden 64, 2 layers, vocab 1000; Sonata with 3 stages), random weights, nothing
downloaded, and prints PASS / FAIL per check:

  1  wrap() auto-detects the adapter (sonata) and finds the stem / token widths
  2  all-black input (no code columns, zero code columns, a NaN-padded batch of two) gives the unwrapped logits,
     and leaves the RNG stream where the unwrapped host leaves it (shuffle_orders=True consumes randperm)
  3  a coloured input changes the projector input; the code columns equal a Sonata whose stem Linear is widened
     to in_channels + 3 (known answer, real Sonata class)
  4  a training forward with labels gives a finite loss = L_AR + regularizers; backward reaches every rgbb
     parameter; the code-stem gradient agrees with a central finite difference
  5  generate() with coloured point_clouds (SDPA) runs, calls the encoder once (prefill) and its first token is the
     argmax of the same forward
  6  unwrap() restores the state dict exactly, removes every hook and gives the unwrapped logits again
  7  SpatialLM's own freezing recipes (spatiallm.tuner.framework.adapter.init_adapter, substring match) leave
     every rgbb.* parameter trainable; the plugin's flags re-applied after them fix the code columns exactly where
     the recipe freezes the point encoder (train_code_stem="auto")
  8  prototype_passes="auto" picks "separate" for Sonata without flash attention ("batched" with flash); the max
     abs prototype difference batched vs separate is measured (shuffle_orders on, and off with each serialization
     order first, also on scenes with a small opening group); FAIL if auto picked batched and batched is not exact
  9  save_adapter / wrap(adapter=...) round trip on the real host
  10 a bfloat16 host (inference.py's torch_dtype): plugin stays float32, all-black logits unchanged (runs last:
     it casts the host)
  11 ``spatiallm-rgbb infer --compat`` on a tiny SpatialLM checkpoint folder (save_pretrained + the offline
     tokenizer), black scene; without --compat it fails where flash_attn is missing
  12 infer --adapter + --layout oracle, single file: the oracle colours furniture, wall and opening
  13 infer on a folder of clouds with a folder of oracle layouts
  14 apply_lora with the installed peft + one train step + save/load_lora_bundle round trip

On CPU / without flash_attn the run enables the opt-in compatibility layer ``spatiallm_rgbb.compat`` (what
``infer --compat`` enables; ``--no-compat`` turns it off and the affected checks then fail), whose fixes apply only
where needed and print one line each:

- SpatialLM builds Sonata without passing ``enable_flash``; Sonata's default True asserts "Make sure flash_attn is
  installed." without flash_attn: while enabled, Sonata defaults to ``enable_flash=False``.
- spconv's CPU build (2.3.x) asserts "cpu don't support act and bias" for a biased conv in eval mode: on CPU the bias
  is added after the conv, as spconv's training path does.
- spconv's CPU backward asks for a CUDA stream it does not use on the CPU path: without CUDA that lookup returns 0.
- spconv's CPU kernels are wrong with more than one torch thread: its ops run on one thread (the default here is
  ``--threads 1`` anyway).

The code lives in benchmarks/real_spatiallm/ (see its __init__).
It contains no SpatialLM code: everything SpatialLM is imported from your installation.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from real_spatiallm.runner import main  # noqa: E402  (after the path insertion)

if __name__ == "__main__":
    sys.exit(main())
