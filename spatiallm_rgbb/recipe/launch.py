"""Finding SpatialLM's tuner, and relaunching under torchrun on the conditions SpatialLM's ``train.py`` uses.

SpatialLM's ``train.py`` relaunches itself with ``torchrun`` when ``FORCE_TORCHRUN`` is ``1`` / ``true`` or more
than one accelerator is visible, reading ``NNODES`` (default 1), ``NODE_RANK`` (0), ``NPROC_PER_NODE`` (the device
count), ``MASTER_ADDR`` (127.0.0.1), ``MASTER_PORT`` (random in 20001..29999) and ``STANDALONE``. This command does
the same, with the same variables and defaults, but each rank runs :mod:`spatiallm_rgbb.recipe.worker` (SpatialLM's
``run_exp`` with the plugin switched on) instead of ``spatiallm/tuner/trainer.py``. torchrun runs as
``python -m torch.distributed.run`` of this interpreter (the same environment), and on a machine without
accelerators ``NPROC_PER_NODE`` defaults to 1 (SpatialLM would pass 0).
"""

from __future__ import annotations

import importlib
import json
import os
import random
import sys
import types
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from ..cliutils import MissingDependency

WORKER_MODULE = "spatiallm_rgbb.recipe.worker"
#: set in every torchrun worker's environment: the worker never relaunches
RELAUNCHED_ENV = "SPATIALLM_RGBB_RELAUNCHED"
#: the worker turns spatiallm_rgbb.compat on when this is 1
COMPAT_ENV = "SPATIALLM_RGBB_COMPAT"
#: the SpatialLM source folder (also read by the tests)
SRC_ENV = "SPATIALLM_SRC"

_INSTALL_HINT = (
    "install SpatialLM (its source tree: git clone https://github.com/manycore-research/SpatialLM, then "
    "pip install -e . there, or pass --spatiallm_src PATH / set SPATIALLM_SRC=PATH) and its training extras "
    "(pip install omegaconf 'datasets<=3.6.0' 'accelerate<=1.7.0' wandb)"
)


class SpatialLMMissing(MissingDependency):
    """SpatialLM's tuner cannot be imported; the message says what to install."""


def _truthy(value: Optional[str]) -> bool:
    return str(value or "0").lower() in ("1", "true", "y")


def add_source_path(src: Optional[str]) -> Optional[str]:
    """Put a SpatialLM source tree first on ``sys.path`` (and return its absolute path); None: nothing.

    Raises:
        SpatialLMMissing: the folder has no ``spatiallm/`` package.
    """
    if not src:
        return None
    root = os.path.abspath(src)
    if not (Path(root) / "spatiallm" / "tuner" / "trainer.py").is_file():
        raise SpatialLMMissing(f"--spatiallm_src {src}: no spatiallm/tuner/trainer.py there; {_INSTALL_HINT}")
    if root not in sys.path:
        sys.path.insert(0, root)
    return root


def import_tuner(src: Optional[str] = None) -> types.SimpleNamespace:
    """SpatialLM's tuner modules: ``trainer`` (run_exp, run_sft, CustomSeq2SeqTrainer, load_model), ``mm_plugin``,
    ``utils`` (get_device_count, is_env_enabled), and ``root`` (the source folder).

    Raises:
        SpatialLMMissing: SpatialLM or one of the packages its tuner imports is missing (named).
    """
    add_source_path(src or os.environ.get(SRC_ENV))
    try:
        trainer = importlib.import_module("spatiallm.tuner.trainer")
        mm_plugin = importlib.import_module("spatiallm.tuner.data.mm_plugin")
        utils = importlib.import_module("spatiallm.tuner.framework.utils")
        _import_an_encoder()
    except ImportError as exc:
        missing = getattr(exc, "name", None) or str(exc)
        if missing.split(".")[0] == "spatiallm":
            raise SpatialLMMissing(f"SpatialLM is not importable ({exc}); {_INSTALL_HINT}") from None
        raise SpatialLMMissing(
            f"SpatialLM's tuner needs {missing!r}, which is not installed ({exc}); {_INSTALL_HINT}"
        ) from None
    root = str(Path(trainer.__file__).resolve().parents[2])
    return types.SimpleNamespace(trainer=trainer, mm_plugin=mm_plugin, utils=utils, root=root)


def _import_an_encoder() -> None:
    """SpatialLM's point encoders import their sparse-conv packages only when a model is built: fail here instead,
    when neither Sonata (spconv, torch_scatter, timm) nor SceneScript (torchsparse) imports."""
    try:
        importlib.import_module("spatiallm.model.sonata_encoder")
    except ImportError as first:
        try:
            importlib.import_module("spatiallm.model.scenescript_encoder")
        except ImportError:
            raise first from None


def device_count() -> int:
    """Visible accelerators, as SpatialLM's ``get_device_count`` counts them (CUDA here; 0 on CPU)."""
    try:
        import torch

        return torch.cuda.device_count() if torch.cuda.is_available() else 0
    except ImportError:  # pragma: no cover - torch is a dependency
        return 0


def needs_torchrun(env: Mapping[str, str], devices: int) -> bool:
    """SpatialLM's condition: ``FORCE_TORCHRUN`` on, or more than one device; never inside a torchrun worker."""
    if _truthy(env.get(RELAUNCHED_ENV)) or "LOCAL_RANK" in env:
        return False
    return _truthy(env.get("FORCE_TORCHRUN")) or devices > 1


def torchrun_command(args: Sequence[str], env: Mapping[str, str], devices: int,
                     python: str = sys.executable) -> Tuple[List[str], Dict[str, str]]:
    """The torchrun command line and environment for ``args`` (the command's own arguments after ``train``).

    Reads NNODES, NODE_RANK, NPROC_PER_NODE, MASTER_ADDR, MASTER_PORT, STANDALONE and OPTIM_TORCH as SpatialLM's
    train.py does. Returns ``(argv, env)``.

    Raises:
        ValueError: a variable that must be a non-negative integer is not (named).
    """
    def count(name: str, default: int, minimum: int) -> str:
        raw = env.get(name, str(default))
        if not str(raw).isdigit() or int(raw) < minimum:
            raise ValueError(f"{name}={raw!r}: expected an integer >= {minimum}")
        return str(int(raw))

    port = env.get("MASTER_PORT") or str(random.randint(20001, 29999))
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"MASTER_PORT={port!r}: expected a port number 1..65535")
    argv = [python, "-m", "torch.distributed.run"]
    if _truthy(env.get("STANDALONE")):
        argv.append("--standalone")
    argv += ["--nnodes", count("NNODES", 1, 1), "--node_rank", count("NODE_RANK", 0, 0),
             "--nproc_per_node", count("NPROC_PER_NODE", max(devices, 1), 1),
             "--master_addr", env.get("MASTER_ADDR", "127.0.0.1"), "--master_port", port,
             "-m", WORKER_MODULE, *args]
    out = dict(env)
    out[RELAUNCHED_ENV] = "1"
    if _truthy(env.get("OPTIM_TORCH", "1")):  # what SpatialLM sets for DDP
        out["PYTORCH_CUDA_ALLOC_CONF"] = "expandable_segments:True"
        out["TORCH_NCCL_AVOID_RECORD_STREAMS"] = "1"
    return argv, out


def with_source_on_path(env: Dict[str, str], src: Optional[str]) -> Dict[str, str]:
    """``env`` with the SpatialLM source folder first on PYTHONPATH (so the torchrun workers import it too)."""
    if not src:
        return env
    out = dict(env)
    out["PYTHONPATH"] = os.pathsep.join([src] + [p for p in out.get("PYTHONPATH", "").split(os.pathsep) if p])
    out[SRC_ENV] = src
    return out


def deepspeed_stage(value: Any, base: Optional[str] = None) -> Optional[int]:
    """The ZeRO stage of a ``deepspeed:`` value (a json file path or a dict); None when there is none.

    Raises:
        FileNotFoundError / ValueError: a config file that is missing or not JSON (named).
    """
    if value in (None, "", False):
        return None
    config = value
    if isinstance(value, str):
        path = Path(value)
        if not path.is_absolute() and base is not None and not path.exists():
            path = Path(base) / path
        if not path.is_file():
            raise FileNotFoundError(f"deepspeed: {value}: no such DeepSpeed config file")
        try:
            config = json.loads(path.read_text(encoding="utf-8"))
        except ValueError as exc:
            raise ValueError(f"deepspeed: {value}: not a JSON file ({exc})") from None
    if not isinstance(config, Mapping):
        raise ValueError(f"deepspeed: expected a JSON file or a mapping, got {type(value).__name__}")
    zero = config.get("zero_optimization") or {}
    stage = zero.get("stage") if isinstance(zero, Mapping) else None
    return None if stage is None else int(stage)


def check_deepspeed(spl_args: Mapping[str, Any], base: Optional[str] = None) -> Optional[int]:
    """Refuse ZeRO-3 (named) before any work; other stages pass through to SpatialLM's Trainer unchanged.

    ZeRO-3 partitions every parameter and gathers it only around module calls; the plugin was not made
    ZeRO-3-safe (nothing gathers the parameters it touches outside its modules' own calls, such as the encoder
    stem it widens) and was never run under it.
    """
    stage = deepspeed_stage(spl_args.get("deepspeed"), base)
    if stage == 3:
        raise ValueError(
            f"deepspeed: {spl_args.get('deepspeed')} sets ZeRO stage 3 (zero_optimization.stage = 3), which the "
            "RGBB plugin does not support (it was not made ZeRO-3-safe: nothing gathers the partitioned parameters "
            "it touches outside module calls); use ZeRO stage 0, 1 or 2, or rgbb.enabled=false for SpatialLM's recipe without the plugin"
        )
    return stage


__all__ = [
    "COMPAT_ENV",
    "RELAUNCHED_ENV",
    "SRC_ENV",
    "SpatialLMMissing",
    "add_source_path",
    "check_deepspeed",
    "deepspeed_stage",
    "device_count",
    "import_tuner",
    "needs_torchrun",
    "torchrun_command",
    "with_source_on_path",
]
