"""Switching the plugin on inside SpatialLM's own tuner, by patching its module attributes in-process.

SpatialLM's ``run_sft`` (``spatiallm/tuner/trainer.py``) looks up, at call time, four names this module replaces
for the duration of a run (:class:`RecipeSession`; undone exactly by :meth:`RecipeSession.close`):

* ``trainer.load_model`` -> SpatialLM's ``load_model`` (from_pretrained, ``num_bins``, its freezing flags through
  ``init_adapter``), then :func:`spatiallm_rgbb.wrap` with the ``rgbb:`` block's config: the plugin's parameters are
  created after SpatialLM's freezing and are all trainable (``train_code_stem`` decides the stem's code columns),
  initialised from a side RNG stream so the run's own random stream (data order, augmentation) is the plain run's;
* ``trainer.CustomSeq2SeqTrainer`` -> a subclass (:func:`rgbb_trainer_class`) whose optimizer puts the plugin's
  parameters in their own group (:func:`spatiallm_rgbb.train.optim.create_rgbb_optimizer`), which adds
  :class:`~spatiallm_rgbb.train.callback.RGBBLoggingCallback` and
  :class:`~spatiallm_rgbb.train.checkpoint.RGBBCheckpointCallback` first (so SpatialLM's reporters see the RGBB
  terms and every ``checkpoint-N/`` holds ``rgbb_adapter/``), marks each checkpoint complete once it is fully
  written (:mod:`.outputs`), and writes ``rgbb_adapter/`` beside the final model in ``output_dir``;
* ``mm_plugin.SpatialLMPlugin`` and ``mm_plugin.get_points_and_colors`` -> the code columns (:mod:`.mm_codes`).

Everything else (datasets, template, augmentation, collator, Trainer, resume) is SpatialLM's code as it is.
"""

from __future__ import annotations

import types
from pathlib import Path
from typing import Any, Optional

from ..compat.patching import PatchSet
from .mm_codes import recording_reader, rgbb_plugin_class
from .options import RecipeOptions
from .outputs import CompleteCheckpointCallback, save_final_adapter
from .scene_codes import CodeCache


def _wrap_off_the_stream(model: Any, config: Any) -> None:
    """``wrap`` with its random initialisation drawn from a side stream (seed: torch's initial seed + 17, i.e.
    SpatialLM's ``seed`` + 17 after its ``set_seed``): the global RNG stream is left where the plain run has it, so
    the data order and every later draw match SpatialLM's run without the plugin, and every rank builds the same
    plugin."""
    import torch

    from ..wrap import wrap

    devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed((torch.initial_seed() + 17) % (2 ** 63))
        wrap(model, config)


def wrapped_load_model(original, options: RecipeOptions):
    """SpatialLM's ``load_model`` followed by :func:`spatiallm_rgbb.wrap` (same signature as SpatialLM's)."""

    def load_model(tokenizer, data_args, model_args, finetuning_args, is_trainable: bool = False):
        model = original(tokenizer, data_args, model_args, finetuning_args, is_trainable)
        _wrap_off_the_stream(model, options.config)
        if not is_trainable:
            model.requires_grad_(False)
            model.eval()
        return model

    load_model.__wrapped__ = original  # type: ignore[attr-defined]
    return load_model


def rgbb_trainer_class(base: type) -> type:
    """A subclass of SpatialLM's ``CustomSeq2SeqTrainer``: the plugin's optimizer group, callbacks, adapter saves."""
    from ..train.callback import add_rgbb_callbacks

    class RGBBSeq2SeqTrainer(base):  # type: ignore[misc, valid-type]
        """SpatialLM's trainer with the RGBB plugin's optimizer group, logging and adapter checkpoints."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            add_rgbb_callbacks(self, logging=True, checkpoints=True)
            self.add_callback(CompleteCheckpointCallback())  # last: after every other on_save

        def create_optimizer(self):
            """The Trainer's optimizer (``args.optim``) over the host's groups at ``learning_rate`` and the plugin's
            at the ``rgbb:`` block's ``plugin_lr`` / ``plugin_lr_ratio`` (SpatialLM's scheduler scales both)."""
            if self.optimizer is None:
                from ..train.optim import create_rgbb_optimizer

                self.optimizer = create_rgbb_optimizer(self.model, self.args)
            return self.optimizer

        def save_model(self, output_dir: Optional[str] = None, _internal_call: bool = False) -> None:
            super().save_model(output_dir, _internal_call=_internal_call)
            if not _internal_call and self.args.should_save:  # the final save of run_sft
                save_final_adapter(self.model, Path(output_dir or self.args.output_dir))

    RGBBSeq2SeqTrainer.__qualname__ = f"RGBB{base.__name__}"
    return RGBBSeq2SeqTrainer


class RecipeSession:
    """The patches that switch the plugin on in SpatialLM's tuner (see the module docstring).

    Use as a context manager, or :meth:`open` / :meth:`close`. With ``options.enabled`` False nothing is patched
    (SpatialLM's recipe runs as it is).
    """

    def __init__(self, tuner: types.SimpleNamespace, options: RecipeOptions) -> None:
        self.tuner, self.options = tuner, options
        self.patches = PatchSet()
        self.cache = CodeCache(options.semantic_source, options.box_margin)

    def open(self) -> "RecipeSession":
        if not self.options.enabled:
            return self
        trainer, mm = self.tuner.trainer, self.tuner.mm_plugin
        self.patches.setattr(trainer, "load_model", wrapped_load_model(trainer.load_model, self.options))
        self.patches.setattr(trainer, "CustomSeq2SeqTrainer", rgbb_trainer_class(trainer.CustomSeq2SeqTrainer))
        self.patches.setattr(mm, "SpatialLMPlugin", rgbb_plugin_class(mm.SpatialLMPlugin, self.cache))
        self.patches.setattr(mm, "get_points_and_colors", recording_reader(mm.get_points_and_colors))
        return self

    def close(self) -> None:
        self.patches.restore()

    def __enter__(self) -> "RecipeSession":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_recipe(spl_args: dict, options: RecipeOptions, tuner: types.SimpleNamespace) -> None:
    """SpatialLM's ``run_exp(spl_args)`` with the plugin switched on (one process, or one torchrun rank)."""
    with RecipeSession(tuner, options):
        tuner.trainer.run_exp(dict(spl_args))


__all__ = ["RecipeSession", "rgbb_trainer_class", "run_recipe", "wrapped_load_model"]
