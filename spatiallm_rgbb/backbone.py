"""``swap_backbone``: install another registered point encoder on a host.

The host keeps receiving a token tensor: when the new encoder returns a point structure (Utonia / PTv3 with
``enc_mode=True``), a small :class:`TokenTensorOutput` hook on it returns the structure's ``feat``. That hook
belongs to the swap, not to ``wrap``: it is attached through a :class:`~spatiallm_rgbb.hooks.runtime.HookRuntime`
kept on the installed encoder (``encoder._rgbb_swap_hooks``) and detached when that encoder is swapped out again
(the encoder ``swap_backbone`` returns carries no hook of the plugin's); ``unwrap`` leaves it, since the host needs
it to read tokens from the swapped encoder. When the token
width changes, the projector's input Linear is rebuilt (newly initialised, with a warning). A wrapped host is
re-wrapped with the same config; plugin weights whose shapes still fit are kept, the others are re-initialised
(with a warning).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any, Optional

import torch
from torch import nn

from .adapters import build_backbone, get_adapter
from .config import RGBBConfig
from .hooks.runtime import HookRuntime, ModelHook
from .module import PLUGIN_ATTR
from .plugin_state import load_plugin_state
from .containers import find_wrapped_host, is_wrapped
from .wrap import attach, projector_in_features, unwrap

SWAP_HOOKS_ATTR = "_rgbb_swap_hooks"


class TokenTensorOutput(ModelHook):
    """Post hook turning a point-structure output into its ``feat`` tensor (tensor outputs pass through)."""

    def post_forward(self, module: nn.Module, args: Any, output: Any) -> Any:
        if isinstance(output, torch.Tensor):
            return None
        if isinstance(output, Mapping) and "feat" in output:
            return output["feat"]
        raise TypeError(f"{type(module).__name__} returned {type(output).__name__}, which holds no 'feat' tokens")


def _token_width(backbone: nn.Module, adapter, sample_device: torch.device) -> int:
    """Token width of an encoder: run it once on a small synthetic cloud (eval mode, no grad, RNG preserved)."""
    stem = adapter.stem(backbone)
    n = 64
    g = torch.Generator().manual_seed(0)
    grid = torch.randint(0, 16, (n, 3), generator=g)
    feat = torch.rand(n, stem.in_features, generator=g)
    feat[:, :3] = grid.float() * 0.05
    data = {"coord": feat[:, :3].clone(), "grid_coord": grid, "feat": feat, "batch": torch.zeros(n, dtype=torch.long)}
    data = {k: v.to(sample_device) for k, v in data.items()}
    was_training = backbone.training
    rng = torch.get_rng_state()
    try:
        backbone.eval()
        with torch.no_grad():
            out = backbone(data)
    finally:
        backbone.train(was_training)
        torch.set_rng_state(rng)
    return int(adapter.token_features(out).shape[-1])


def _rebuild_projector_input(projector: nn.Module, width: int) -> nn.Module:
    if isinstance(projector, nn.Linear):
        new = nn.Linear(width, projector.out_features, bias=projector.bias is not None)
        return new.to(device=projector.weight.device, dtype=projector.weight.dtype)
    for name, layer in projector.named_modules():
        if isinstance(layer, nn.Linear):
            new = nn.Linear(width, layer.out_features, bias=layer.bias is not None).to(
                device=layer.weight.device, dtype=layer.weight.dtype
            )
            parent = projector.get_submodule(name.rsplit(".", 1)[0]) if "." in name else projector
            setattr(parent, name.rsplit(".", 1)[-1], new)
            return projector
    raise TypeError(f"cannot rebuild the input side of projector {type(projector).__name__}: no nn.Linear in it")


def swap_backbone(
    model: nn.Module,
    name: str,
    module: Optional[nn.Module] = None,
    config: Optional[RGBBConfig] = None,
    **build_kwargs: Any,
) -> nn.Module:
    """Install a point encoder on ``model`` (in place) and return the previous one.

    Args:
        model: the host (wrapped or not).
        name: a registered adapter name (``"sonata"``, ``"utonia"``, ...).
        module: a loaded encoder (e.g. a Utonia PTv3); built from the registry with ``build_kwargs`` when None.
        config: the attribute names to use when the host is not wrapped (default ``RGBBConfig()``).

    Returns:
        The encoder that was installed before.
    """
    backbone_adapter = get_adapter(name)
    wrapped = is_wrapped(model)
    model = find_wrapped_host(model) if wrapped else model
    plugin_config = getattr(model, PLUGIN_ATTR).config if wrapped else (config or RGBBConfig())
    backbone_attr, projector_attr = plugin_config.backbone_attr, plugin_config.projector_attr
    old = getattr(model, backbone_attr)
    if module is None:
        module = build_backbone(name, **build_kwargs)
    elif build_kwargs:
        raise ValueError(f"build keywords {sorted(build_kwargs)} were given together with module=; pass one or the other")
    device = next(old.parameters()).device if any(True for _ in old.parameters()) else torch.device("cpu")
    module = module.to(device=device, dtype=torch.float32)
    backbone_adapter.stem(module)  # fails early with the path it looked for

    saved_state = None
    if wrapped:
        saved_state = {k: v.detach().clone() for k, v in getattr(model, PLUGIN_ATTR).state_dict().items()}
        unwrap(model)

    if module is not old:
        _detach_swap_hooks(old)  # the encoder handed back carries no hook of ours
    if getattr(module, SWAP_HOOKS_ATTR, None) is None:
        swap_hooks = HookRuntime()
        swap_hooks.add(module, TokenTensorOutput())
        object.__setattr__(module, SWAP_HOOKS_ATTR, swap_hooks)  # a plain attribute, not a submodule
    setattr(model, backbone_attr, module)

    projector = getattr(model, projector_attr)
    new_width = _token_width(module, backbone_adapter, device)
    old_width = projector_in_features(projector)
    if new_width != old_width:
        warnings.warn(
            f"swap_backbone: the new encoder's token width is {new_width}, the projector took {old_width}; the "
            f"projector's input Linear was rebuilt ({new_width} -> ...) with fresh weights and needs training",
            stacklevel=2,
        )
        setattr(model, projector_attr, _rebuild_projector_input(projector, new_width))

    if wrapped:
        cfg = RGBBConfig.from_dict({**plugin_config.to_dict(), "backbone_adapter": name})
        plugin = attach(model, cfg)
        dropped = load_plugin_state(model, plugin, saved_state, source="the adapter before swap_backbone", strict=False)
        plugin.remember_host_weights(model)
        if dropped:
            warnings.warn(
                f"swap_backbone: the RGBB adapter's widths changed; re-initialised {dropped}", stacklevel=2
            )
    return old


def _detach_swap_hooks(module: nn.Module) -> None:
    """Undo the hooks an earlier ``swap_backbone`` put on ``module`` (if any)."""
    swap_hooks = module.__dict__.pop(SWAP_HOOKS_ATTR, None)
    if swap_hooks is not None:
        swap_hooks.remove_all()
