"""A point-LLM "package" that registers its own ``model_type`` with transformers on import, as SpatialLM does.

Only the plugin's loader imports it (``infer --host_module standin_host`` / ``load_model(host_module=...)``); the
tests save its folders without importing it (a reference host saved, then its ``config.json`` given this type),
so that a process which never imported this module sees the type unregistered.
"""

from __future__ import annotations

from transformers import AutoConfig, AutoModelForCausalLM

from spatiallm_rgbb.models.host import SpatialLMLikeConfig, SpatialLMLikeForCausalLM

MODEL_TYPE = "rgbb_test_standin"


class StandinConfig(SpatialLMLikeConfig):
    """The reference host's config under another model type."""

    model_type = MODEL_TYPE


class StandinForCausalLM(SpatialLMLikeForCausalLM):
    """The reference host under another model type."""

    config_class = StandinConfig


AutoConfig.register(MODEL_TYPE, StandinConfig)
AutoModelForCausalLM.register(StandinConfig, StandinForCausalLM)
