"""``RGBBConfig``: every knob of the RGBB adapter, saved as JSON beside the adapter weights."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Dict


@dataclass
class RGBBConfig:
    """Configuration of the RGBB adapter (feature hook, routed semantic shift, loss hook).

    Attributes:
        alpha: residual scale of the semantic shift, ``h' = h + alpha * sum_k w_k delta_k`` (fixed, not learned).
        lambda_ratio: weight of ``KL(p_gt || p_hat)`` (auxiliary ratio head against the point-count ratio).
        lambda_budget: weight of ``||w_bar - p_gt||^2`` (mean routing mass against the point-count ratio).
        lambda_entropy: weight of the routing entropy ``H(w)``, *subtracted* from the loss (maximised).
        eps: numerical stabiliser inside ``log(w + eps)`` of the entropy.
        use_shift: build and apply the routed semantic shift; ``False`` keeps only the input code (the paper's
            "raw + RGBB, no shift" variant) and adds no regularizers.
        delta_hidden: hidden width of each per-group delta MLP ``phi_k``.
        router_hidden: hidden width of the token router ``r``.
        aux_hidden: hidden width of the auxiliary ratio head ``g``.
        backbone_adapter: a registered adapter name (``spatiallm_rgbb.adapters.registered_adapters()``) or
            ``"auto"`` to detect it from the backbone's structure.
        backbone_attr: attribute of the host holding the point encoder (SpatialLM: ``point_backbone``).
        projector_attr: attribute of the host holding the projector (SpatialLM: ``point_proj``).
        stem_path: dotted path of the encoder's input Linear inside the backbone (Sonata / Utonia:
            ``embedding.stem.linear``); ``None`` lets the adapter decide.
        prototype_passes: how the class-filtered passes run: ``"batched"`` (all subsets of a call in one encoder
            call), ``"separate"`` (one call per subset) or ``"auto"`` (batched where the adapter reports the
            encoder batch-invariant, so the prototypes are exact either way).
        prototype_grad: ``"auto"`` (filtered passes without autograd when no backbone parameter requires grad),
            ``"always"`` or ``"never"``. Without autograd the stem's code columns learn from the main pass only.
        prototype_point_budget: opt-in approximate prototypes: at most this many points per group and scene
            enter the filtered passes (a seeded random choice); ``None`` (default) is exact.
        prototype_seed: seed of that choice.
        train_code_stem: whether the stem's 3 code columns train. ``False`` keeps them fixed (zero for a new
            adapter, the saved values for a loaded one): the code then acts only through the class-filtered passes
            and the routed shift, and with a frozen encoder nothing back-propagates into the encoder at all (the
            cheapest training recipe: no backward through the point tower). ``True`` (default) is the paper's
            method; with a frozen encoder its backward still runs through the encoder to reach those columns.
    """

    alpha: float = 0.1
    lambda_ratio: float = 0.01
    lambda_budget: float = 0.01
    lambda_entropy: float = 0.001
    eps: float = 1e-6
    use_shift: bool = True
    delta_hidden: int = 64
    router_hidden: int = 128
    aux_hidden: int = 32
    backbone_adapter: str = "auto"
    backbone_attr: str = "point_backbone"
    projector_attr: str = "point_proj"
    stem_path: Any = None
    prototype_passes: str = "auto"
    prototype_grad: str = "auto"
    prototype_point_budget: Any = None
    prototype_seed: int = 0
    train_code_stem: bool = True
    extra: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.alpha >= 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha}")
        for name in ("lambda_ratio", "lambda_budget", "lambda_entropy"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.eps > 0:
            raise ValueError(f"eps must be > 0, got {self.eps}")
        if self.prototype_passes not in ("auto", "batched", "separate"):
            raise ValueError(f"prototype_passes must be 'auto', 'batched' or 'separate', got {self.prototype_passes!r}")
        if self.prototype_grad not in ("auto", "always", "never"):
            raise ValueError(f"prototype_grad must be 'auto', 'always' or 'never', got {self.prototype_grad!r}")
        if self.prototype_point_budget is not None and int(self.prototype_point_budget) < 1:
            raise ValueError(f"prototype_point_budget must be a positive integer or None, got {self.prototype_point_budget}")
        if not isinstance(self.train_code_stem, bool):
            raise ValueError(f"train_code_stem must be True or False, got {self.train_code_stem!r}")
        for name in ("delta_hidden", "router_hidden", "aux_hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Dict[str, Any]) -> "RGBBConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown RGBBConfig fields {unknown}; known fields: {sorted(known)}")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)
