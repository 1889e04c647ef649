"""Fine-tuning helpers around the stock ``transformers.Trainer`` (no Trainer subclass needed).

* :class:`RGBBLoggingCallback`: the plugin's loss terms and routing statistics in the Trainer's logs;
  :func:`add_rgbb_callbacks` puts it (and the checkpoint callback) first so TensorBoard / W&B see them.
* :class:`RGBBCheckpointCallback`, :func:`adapter_from_checkpoint`: the adapter in every checkpoint, resume of
  PEFT runs, ``save_adapter`` output from a checkpoint.
* :func:`apply_lora`, :func:`save_lora_bundle`, :func:`load_lora_bundle`: PEFT LoRA on the LLM beside the
  trainable RGBB adapter and projector.
* :func:`create_rgbb_optimizer`, :func:`rgbb_parameter_groups`: the plugin's own optimizer group and learning
  rate (``RGBBConfig.plugin_lr`` / ``plugin_lr_ratio``) for the stock Trainer (``optimizers=``).
* :func:`apply_freezing`: SpatialLM's freezing recipes (``train_proj_only``, ``freeze_point_tower``,
  ``freeze_language_tower``) as one argument.
* :func:`training_footprint`, :func:`spatiallm11_parameter_report`: trainable-parameter and optimizer-state sizes.
* :class:`InMemorySceneDataset`, :class:`MinimalSceneCollator`: a minimal in-memory dataset for tests and examples.
"""

from .callback import RGBBLoggingCallback, add_rgbb_callbacks, find_wrapped_host
from .checkpoint import (
    ADAPTER_SUBDIR,
    RGBBCheckpointCallback,
    adapter_from_checkpoint,
    allow_numpy_rng_state,
    load_checkpoint_tensors,
    restore_adapter,
)
from .data import InMemorySceneDataset, MinimalSceneCollator, encode_sample
from .freezing import FREEZING_RECIPES, apply_freezing
from .lora import (
    DEFAULT_TARGET_MODULES,
    apply_lora,
    is_lora_bundle,
    load_lora_bundle,
    route_tuner_through_call,
    save_lora_bundle,
)
from .optim import create_rgbb_optimizer, plugin_learning_rate, rgbb_parameter_groups
from .memory import TrainingFootprint, optimizer_state_bytes, saving, spatiallm11_parameter_report, training_footprint

__all__ = [
    "ADAPTER_SUBDIR",
    "DEFAULT_TARGET_MODULES",
    "FREEZING_RECIPES",
    "InMemorySceneDataset",
    "MinimalSceneCollator",
    "RGBBCheckpointCallback",
    "RGBBLoggingCallback",
    "TrainingFootprint",
    "adapter_from_checkpoint",
    "add_rgbb_callbacks",
    "allow_numpy_rng_state",
    "apply_freezing",
    "apply_lora",
    "create_rgbb_optimizer",
    "encode_sample",
    "find_wrapped_host",
    "is_lora_bundle",
    "load_checkpoint_tensors",
    "load_lora_bundle",
    "optimizer_state_bytes",
    "plugin_learning_rate",
    "restore_adapter",
    "rgbb_parameter_groups",
    "route_tuner_through_call",
    "save_lora_bundle",
    "saving",
    "spatiallm11_parameter_report",
    "training_footprint",
]
