"""``RGBBConfig``: every knob of the RGBB adapter, saved as JSON beside the adapter weights.

PEFT-style: a dataclass whose fields carry ``metadata={"help": ..., "read": ...}``. ``read`` says when the plugin
reads the field:

- ``"live"``: at every forward (changing ``config.alpha`` on a wrapped model takes effect at the next call);
- ``"wrap"``: once, when :func:`spatiallm_rgbb.wrap` builds the plugin (the module structure depends on it; to
  change it, ``unwrap`` and ``wrap`` again);
- ``"set_trainable"``: when the plugin's trainable flags are set (``wrap``, ``apply_freezing``, ``apply_lora``);
- ``"optimizer"``: when the optimizer is built (:func:`spatiallm_rgbb.train.create_rgbb_optimizer`, the ``train``
  command): the plugin's own parameter group and its learning rate.

Each field is declared once: its type is its annotation (``float``, ``Optional[int]``, a ``Literal`` of choices),
its default, help, read time and, for a number, its range (``metadata["check"]``: ``">=0"``, ``">0"``, ``">=1"``)
are its ``field(...)``. Every value is validated in one place, :func:`check_field` (which reads those), on
construction AND on every later assignment, and :meth:`RGBBConfig.from_saved` applies the same checks to a saved
file (naming the file).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, Literal, Mapping, Optional, Tuple, Union

__all__ = ["ConfigTypeError", "FORMAT1_REQUIRED_FIELDS", "LEGACY_FIELDS", "RGBBConfig", "check_field", "field_help"]


class ConfigTypeError(TypeError, ValueError):
    """A config value of the wrong type (``use_shift="no"``, ``alpha="0.1"``): a ``TypeError`` that is also a
    ``ValueError``, so code catching either for a bad config sees it."""

PrototypePasses = Literal["auto", "batched", "separate"]
PrototypeGrad = Literal["auto", "always", "never"]
CodeInit = Literal["matched", "linear", "zero"]
TrainCodeStem = Literal["auto", True, False]

# the fields every format-1 rgbb_config.json carries: the first save_adapter (2026-12-12) wrote exactly these
# (plus "extra"); the prototype options and train_code_stem came later and default when absent
FORMAT1_REQUIRED_FIELDS: Tuple[str, ...] = (
    "alpha", "lambda_ratio", "lambda_budget", "lambda_entropy", "eps", "use_shift", "delta_hidden",
    "router_hidden", "aux_hidden", "backbone_adapter", "backbone_attr", "projector_attr", "stem_path",
)
# written by older versions, read by none: accepted in a saved file (an object) and ignored
LEGACY_FIELDS: Tuple[str, ...] = ("extra",)




def _number(name: str, value: Any, integral: bool) -> Any:
    kind = numbers.Integral if integral else numbers.Real
    if isinstance(value, bool) or not isinstance(value, kind):
        what = "an integer" if integral else "a number"
        raise ConfigTypeError(f"RGBBConfig.{name} must be {what}, got {type(value).__name__} {value!r}")
    out = int(value) if integral else float(value)
    if not integral and not math.isfinite(out):
        raise ValueError(f"RGBBConfig.{name} must be finite, got {out!r}")
    return out


def _in_range(name: str, value: Any, rule: Optional[str]) -> None:
    if rule is None:
        return
    op, bound = rule[:2] if rule[1] == "=" else rule[:1], float(rule[2:] if rule[1] == "=" else rule[1:])
    ok = value >= bound if op == ">=" else value > bound
    if not ok:
        raise ValueError(f"RGBBConfig.{name} must be {op} {bound:g}, got {value!r}")


def _f(default: Any, help: str, read: str, check: Optional[str] = None) -> Any:
    """A field: its default, help text, when it is read, and (numbers) its range rule (``">=0"``, ``">0"``,
    ``">=1"``); its type is the annotation, declared once."""
    meta = {"help": help, "read": read}
    if check is not None:
        meta["check"] = check
    return field(default=default, metadata=meta)


def _kind(annotation: Any) -> Tuple[str, bool, Tuple[Any, ...]]:
    """``(kind, optional, choices)`` of a field's annotation: kind bool / int / float / str / literal."""
    optional = False
    if typing.get_origin(annotation) is Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional, annotation = True, args[0]
    if typing.get_origin(annotation) is Literal:
        return "literal", optional, typing.get_args(annotation)
    kinds = {bool: "bool", int: "int", float: "float", str: "str"}
    if annotation not in kinds:
        raise TypeError(f"RGBBConfig: unsupported field type {annotation!r}")
    return kinds[annotation], optional, ()


_SPECS: Dict[str, Tuple[str, bool, Tuple[Any, ...], Optional[str]]] = {}  # filled below from the annotations


def check_field(name: str, value: Any) -> Any:
    """Validate one field; returns the value normalised (ints stay ints, numbers given for floats become float).

    The rule comes from the field's own declaration: its annotation (the type) and ``metadata["check"]`` (the
    range of a number).

    Raises:
        ConfigTypeError: (a TypeError and a ValueError) wrong type (e.g. ``use_shift="no"``, ``alpha="0.1"``, ``prototype_point_budget=2.5``).
        ValueError: out of range, not finite, or not one of a ``Literal``'s choices; unknown field name.
    """
    if name not in _SPECS:
        raise ValueError(f"unknown RGBBConfig field {name!r}; known fields: {sorted(_SPECS)}")
    kind, optional, choices, rule = _SPECS[name]
    if value is None and optional:
        return None
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigTypeError(f"RGBBConfig.{name} must be True or False, got {type(value).__name__} {value!r}")
        return value
    if kind == "literal" and any(isinstance(c, bool) for c in choices):  # e.g. True / False / "auto"
        if not any(type(value) is type(c) and value == c for c in choices):
            shown = ", ".join(repr(c) for c in choices)
            raise ConfigTypeError(f"RGBBConfig.{name} must be one of {shown}, got {type(value).__name__} {value!r}")
        return value
    if kind in ("str", "literal"):
        if not isinstance(value, str) or not value:
            expected = "a non-empty string or None" if optional else "a non-empty string"
            raise ConfigTypeError(f"RGBBConfig.{name} must be {expected}, got {type(value).__name__} {value!r}")
        if kind == "literal" and value not in choices:
            raise ValueError(f"RGBBConfig.{name} must be one of {list(choices)}, got {value!r}")
        return value
    out = _number(name, value, integral=kind == "int")
    _in_range(name, out, rule)
    return out


@dataclass
class RGBBConfig:
    """Configuration of the RGBB adapter (feature hook, routed semantic shift, loss hook).

    See each field's ``metadata["help"]`` (or :func:`field_help`) and the module docstring for when it is read.
    """

    alpha: float = _f(0.1, "residual scale of the semantic shift, h' = h + alpha * sum_k w_k delta_k (fixed, not "
                      "learned); >= 0", "live", check=">=0")
    lambda_ratio: float = _f(0.01, "weight of KL(p_gt || p_hat), the auxiliary ratio head against the point-count "
                             "ratio; >= 0", "live", check=">=0")
    lambda_budget: float = _f(0.01, "weight of ||w_bar - p_gt||^2, the mean routing mass against the point-count "
                              "ratio; >= 0", "live", check=">=0")
    lambda_entropy: float = _f(0.001, "weight of the routing entropy H(w), subtracted from the loss (maximised); "
                               ">= 0", "live", check=">=0")
    eps: float = _f(1e-6, "numerical stabiliser inside log(w + eps) of the entropy; > 0", "live", check=">0")
    use_shift: bool = _f(True, "build and apply the routed semantic shift; False keeps only the input code (the "
                         "paper's raw + RGBB, no shift variant) and adds no regularizers", "wrap")
    delta_hidden: int = _f(64, "hidden width of each per-group delta MLP phi_k", "wrap", check=">=1")
    router_hidden: int = _f(128, "hidden width of the token router r", "wrap", check=">=1")
    aux_hidden: int = _f(32, "hidden width of the auxiliary ratio head g", "wrap", check=">=1")
    backbone_adapter: str = _f("auto", "a registered backbone adapter name "
                               "(spatiallm_rgbb.adapters.registered_adapters()) or 'auto' to detect it from the "
                               "encoder's structure", "wrap")
    backbone_attr: str = _f("point_backbone", "attribute of the host holding the point encoder (SpatialLM: "
                            "point_backbone)", "wrap")
    projector_attr: str = _f("point_proj", "attribute of the host holding the projector (SpatialLM: point_proj)",
                             "wrap")
    stem_path: Optional[str] = _f(None, "dotted path of the encoder's input Linear inside the backbone (Sonata / "
                                  "Utonia: embedding.stem.linear); None lets the backbone adapter decide", "wrap")
    prototype_passes: PrototypePasses = _f("auto", "how the class-filtered passes run: 'batched' (all subsets of a "
                                           "call in one encoder call), 'separate' (one call per subset) or 'auto' "
                                           "(batched where the backbone adapter reports the encoder "
                                           "batch-invariant, so the prototypes are exact either way)", "live")
    prototype_grad: PrototypeGrad = _f("never", "whether the class-filtered passes run with autograd: 'never' "
                                       "(default: the prototypes enter the shift as constants; the encoder and the "
                                       "stem's code columns learn from the main pass only; measured: full "
                                       "fine-tune peak memory 1.000x instead of 1.19x, the same probe AUC), "
                                       "'auto' (with autograd whenever some encoder parameter trains: the "
                                       "prototypes' gradient also reaches the encoder) or 'always'", "live")
    prototype_point_budget: Optional[int] = _f(None, "opt-in approximate prototypes: at most this many points per "
                                               "group and scene enter the filtered passes (a seeded random "
                                               "choice); None (default) is exact", "live", check=">=1")
    prototype_seed: int = _f(0, "seed of the prototype_point_budget choice; >= 0", "live", check=">=0")
    train_code_stem: TrainCodeStem = _f("auto", "whether the stem's 3 code columns train: 'auto' (default) trains "
                                        "them exactly when some point-encoder parameter trains (full fine-tune, "
                                        "freeze_language_tower) and keeps them at their values with a frozen "
                                        "encoder (freeze_point_tower, train_proj_only, LoRA), where their "
                                        "gradient would back-propagate through the whole frozen encoder; True "
                                        "always trains them (the paper's method), False never does; a fixed "
                                        "code still enters the encoder through its start (code_init) and acts "
                                        "through the class-filtered passes and the shift", "set_trainable")
    code_init: CodeInit = _f("linear", "how the stem's 3 new code columns start in a new adapter: 'matched' "
                             "(uniform, with the RMS of the host stem's own input columns), 'linear' (as "
                             "torch.nn.Linear starts a stem with 3 more inputs: uniform in +-1/sqrt(base + 3)) or "
                             "'zero'; an all-black input gives the unwrapped model's output whatever the start; a "
                             "loaded adapter keeps its saved values", "wrap")
    plugin_lr: Optional[float] = _f(1e-3, "learning rate of the plugin's own optimizer group (code columns, shift, "
                                    "ratio head) in spatiallm_rgbb.train.create_rgbb_optimizer and the train "
                                    "command; None: the host's learning rate; > 0", "optimizer", check=">0")
    plugin_lr_ratio: Optional[float] = _f(None, "when set, the plugin group's learning rate is this multiple of the "
                                          "host's learning rate and plugin_lr is not used; > 0", "optimizer", check=">0")

    def __setattr__(self, name: str, value: Any) -> None:
        super().__setattr__(name, check_field(name, value))

    def to_dict(self) -> Dict[str, Any]:
        """Every field, JSON-ready (what ``save_adapter`` writes under ``rgbb_config``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RGBBConfig":
        """A config from a mapping of field values; fields left out take their defaults, unknown fields raise."""
        if not isinstance(data, Mapping):
            raise TypeError(f"RGBBConfig.from_dict expects a mapping of field values, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown RGBBConfig fields {unknown}; known fields: {sorted(known)}")
        return cls(**data)

    @classmethod
    def from_saved(cls, data: Any, source: str = "rgbb_config") -> "RGBBConfig":
        """A config from a saved file's ``rgbb_config`` object (format 1), strictly.

        The fields of :data:`FORMAT1_REQUIRED_FIELDS` must be present (a missing ``alpha`` never reloads the
        default silently), the later ones default, :data:`LEGACY_FIELDS` are accepted and ignored, anything else
        is refused. Every error is a ``ValueError`` that names ``source`` and the field.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: 'rgbb_config' must be a JSON object, got {_json_type(data)}")
        missing = [k for k in FORMAT1_REQUIRED_FIELDS if k not in data]
        if missing:
            raise ValueError(f"{source}: 'rgbb_config' lacks the required fields {missing}")
        for legacy in LEGACY_FIELDS:
            if legacy in data and not isinstance(data[legacy], Mapping):
                raise ValueError(f"{source}: legacy field 'rgbb_config.{legacy}' must be an object, got "
                                 f"{_json_type(data[legacy])}")
        values = {k: v for k, v in data.items() if k not in LEGACY_FIELDS}
        try:
            return cls.from_dict(values)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{source}: field 'rgbb_config' is invalid: {err}") from None


_HINTS = typing.get_type_hints(RGBBConfig)
_SPECS.update({f.name: (*_kind(_HINTS[f.name]), f.metadata.get("check")) for f in dataclasses.fields(RGBBConfig)})


def _json_type(value: Any) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null",
             int: "an integer", float: "a number"}
    return names.get(type(value), type(value).__name__)


def field_help(name: Optional[str] = None) -> Any:
    """The help text of one field, or ``{field: (help, read)}`` for all of them."""
    fields = {f.name: (f.metadata["help"], f.metadata["read"]) for f in dataclasses.fields(RGBBConfig)}
    if name is not None:
        if name not in fields:
            raise ValueError(f"unknown RGBBConfig field {name!r}; known fields: {sorted(fields)}")
        return fields[name][0]
    return fields
