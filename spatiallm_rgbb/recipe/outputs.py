"""What a run of ``spatiallm-rgbb train`` leaves in ``output_dir``, and loading it back wrapped.

``output_dir/`` (SpatialLM's ``trainer.save_model()``: ``config.json``, ``model.safetensors`` with the host's
weights AND the plugin's ``rgbb.*`` tensors, tokenizer files) plus ``output_dir/rgbb_adapter/``
(:func:`spatiallm_rgbb.save_adapter` with the projector). Every ``output_dir/checkpoint-N/`` likewise holds
``rgbb_adapter/`` and, written last, ``rgbb_checkpoint.json`` (:data:`COMPLETE_MARKER`): a checkpoint without it was
cut short (SIGKILL while saving) and :func:`set_aside_incomplete` renames it to ``checkpoint-N.incomplete`` before
a rerun, so SpatialLM's resume (``get_last_checkpoint(output_dir)``) takes the last complete one.

Stock ``AutoModelForCausalLM.from_pretrained(output_dir)`` builds the unwrapped host and drops the ``rgbb.*``
tensors with only a warning; :func:`load_trained` loads the wrapped model in one call, and
:func:`check_rgbb_weights_used` turns the silent drop into an error.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, List, Optional, Tuple, Union

from transformers import TrainerCallback

from ..adapter_io import rgbb_keys_in  # noqa: F401 - re-exported (the recipe's API)
from ..atomic_io import atomic_write_json
from ..train.checkpoint import ADAPTER_SUBDIR

PathLike = Union[str, os.PathLike]
COMPLETE_MARKER = "rgbb_checkpoint.json"
INCOMPLETE_SUFFIX = ".incomplete"
_WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json")


class CompleteCheckpointCallback(TrainerCallback):
    """At ``on_save`` (after the Trainer wrote ``checkpoint-N`` and the adapter callback its ``rgbb_adapter/``),
    write ``checkpoint-N/rgbb_checkpoint.json`` atomically on the world's process zero."""

    def on_save(self, args, state, control, **kwargs):
        if state.is_world_process_zero:
            folder = Path(args.output_dir) / f"checkpoint-{state.global_step}"
            if folder.is_dir():
                atomic_write_json(folder / COMPLETE_MARKER, {"global_step": int(state.global_step),
                                                              "adapter": ADAPTER_SUBDIR})
        return control


def save_final_adapter(model: Any, output_dir: Path) -> Path:
    """``output_dir/rgbb_adapter/`` (with the projector) beside the final model."""
    from ..adapter_io import save_adapter

    return save_adapter(model, output_dir / ADAPTER_SUBDIR, include_projector=True, host_saved=True)


def set_aside_incomplete(output_dir: PathLike) -> List[Tuple[Path, Path]]:
    """Rename every ``checkpoint-N`` without :data:`COMPLETE_MARKER` to ``checkpoint-N.incomplete[-k]``.

    Returns the ``(old, new)`` pairs. A missing ``output_dir`` is a fresh run (nothing to do).
    """
    root = Path(output_dir)
    moved: List[Tuple[Path, Path]] = []
    if not root.is_dir():
        return moved
    for folder in sorted(root.iterdir()):
        name = folder.name
        if not (folder.is_dir() and name.startswith("checkpoint-") and name[len("checkpoint-"):].isdigit()):
            continue
        if (folder / COMPLETE_MARKER).is_file():
            continue
        target, k = root / (name + INCOMPLETE_SUFFIX), 1
        while target.exists():
            k += 1
            target = root / f"{name}{INCOMPLETE_SUFFIX}-{k}"
        folder.rename(target)
        moved.append((folder, target))
    return moved


def check_rgbb_weights_used(model: Any, folder: PathLike) -> None:
    """Raise when ``folder``'s weights hold ``rgbb.*`` tensors but ``model`` is not wrapped (a stock load).

    Raises:
        ValueError: naming the folder, how many tensors were dropped and the call that keeps them.
    """
    from ..containers import is_wrapped

    keys = rgbb_keys_in(folder)
    if keys and not is_wrapped(model):
        raise ValueError(
            f"{folder}: its weights hold {len(keys)} rgbb.* tensors (a model trained with the RGBB plugin) but the "
            "loaded model is not wrapped: stock from_pretrained drops them with only a warning. Load it with "
            "spatiallm_rgbb.recipe.load_trained(folder) or `spatiallm-rgbb infer -m FOLDER`"
        )


def trained_adapter_dir(folder: PathLike) -> Optional[Path]:
    """``folder/rgbb_adapter`` when it holds a saved adapter, else None."""
    from ..adapter_io import CONFIG_NAME

    candidate = Path(folder) / ADAPTER_SUBDIR
    return candidate if (candidate / CONFIG_NAME).is_file() else None


def load_trained(output_dir: PathLike, dtype: str = "auto", device: str = "auto", host_module: Optional[str] = None,
                 **hub_kwargs: Any):
    """The trained, wrapped model and its tokenizer from an ``output_dir`` (or a ``checkpoint-N``) of this command.

    SpatialLM's model types are registered by importing ``spatiallm`` (put its source on ``sys.path`` or
    ``PYTHONPATH`` first when it is not installed). Returns ``(model, tokenizer)`` in eval mode.

    Raises:
        FileNotFoundError: no such folder, or no ``rgbb_adapter/`` in it (named).
    """
    from ..infer.loading import load_model

    root = Path(output_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{output_dir}: no such folder")
    adapter = trained_adapter_dir(root)
    if adapter is None:
        raise FileNotFoundError(f"{output_dir}: no {ADAPTER_SUBDIR}/ folder (written by spatiallm-rgbb train at each "
                                "checkpoint and at the end)")
    return load_model(root, adapter=adapter, dtype=dtype, device=device, host_module=host_module, **hub_kwargs)


__all__ = ["ADAPTER_SUBDIR", "COMPLETE_MARKER", "CompleteCheckpointCallback", "check_rgbb_weights_used",
           "load_trained", "rgbb_keys_in", "save_final_adapter", "set_aside_incomplete", "trained_adapter_dir"]
