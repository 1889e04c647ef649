"""The benchmark's variants (paper Tables 4 and 5, the backbone swap) and its inference-only controls.

Every trained variant shares the host size, data, seed list, optimiser, schedule, step budget, batch size,
decoding and evaluation; a variant only says

* which code the points carry (``code``): ``"none"`` (raw input, SpatialLM's own 9-column rows), ``"semantic"``
  (the scene's per-point ground-truth groups, i.e. oracle RGBB) or ``"random"`` (a per-scene random permutation of
  those groups: the same number of points per colour, no semantics);
* how the code enters (``fusion``): ``"point"`` (the plugin: code columns into the encoder stem, optionally the
  routed shift), ``"naive"`` (raw tokens + tokens of a second small encoder over the code, see
  :mod:`.naive_fusion`) or ``"none"``;
* the plugin's :class:`~spatiallm_rgbb.RGBBConfig` overrides (``plugin``; ``None`` = host not wrapped), always on
  top of the one shared base config (the package defaults), so no variant gets its own tuning;
* the point encoder (``backbone``): the reference host's Sonata-like encoder or the Utonia-like one installed with
  :func:`spatiallm_rgbb.swap_backbone` before training.

Controls (:class:`Control`) leave a trained model fixed and change only the code presented at inference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

from ..config import RGBBConfig

CODES = ("none", "semantic", "random")
FUSIONS = ("none", "point", "naive")
BACKBONES = ("sonata", "utonia")
GROUPS = ("headline", "components", "interface", "backbone")


@dataclass(frozen=True)
class Variant:
    """One trained row of the benchmark.

    Attributes:
        name: identifier (folder name, JSON key).
        label: the row's text in the tables (paper wording).
        group: table the row belongs to: ``"headline"`` (raw vs RGBB vs full), ``"components"`` (Table 4: loss
            terms), ``"interface"`` (Table 5: random code, naive fusion) or ``"backbone"`` (Utonia swap).
        code: ``"none"``, ``"semantic"`` or ``"random"`` (see the module docstring).
        fusion: ``"none"``, ``"point"`` or ``"naive"``.
        plugin: :class:`RGBBConfig` field overrides on the shared base config, or ``None`` (no plugin).
        backbone: ``"sonata"`` (the reference host's encoder) or ``"utonia"``.
        multi_seed: trained with every benchmark seed (mean and spread) rather than the first seed only.
        controls: run the inference-only controls on this variant's trained models.
    """

    name: str
    label: str
    group: str
    code: str = "semantic"
    fusion: str = "point"
    plugin: Optional[Mapping[str, Any]] = field(default_factory=dict)
    backbone: str = "sonata"
    multi_seed: bool = False
    controls: bool = False

    def __post_init__(self) -> None:
        if self.code not in CODES:
            raise ValueError(f"variant {self.name}: code must be one of {CODES}, got {self.code!r}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"variant {self.name}: fusion must be one of {FUSIONS}, got {self.fusion!r}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"variant {self.name}: backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.group not in GROUPS:
            raise ValueError(f"variant {self.name}: group must be one of {GROUPS}, got {self.group!r}")
        if (self.fusion == "point") != (self.plugin is not None):
            raise ValueError(f"variant {self.name}: fusion 'point' needs plugin overrides (a dict), other fusions plugin=None")
        if (self.code == "none") != (self.fusion == "none"):
            raise ValueError(f"variant {self.name}: code 'none' goes with fusion 'none' and only with it")

    @property
    def uses_code(self) -> bool:
        """Whether the point rows carry the 3 code columns."""
        return self.code != "none"

    def rgbb_config(self, base: Optional[RGBBConfig] = None) -> Optional[RGBBConfig]:
        """The plugin config of this variant: ``base`` (default ``RGBBConfig()``) with the overrides; None if unwrapped."""
        if self.plugin is None:
            return None
        base = base or RGBBConfig()
        return RGBBConfig.from_dict({**base.to_dict(), **dict(self.plugin)})


@dataclass(frozen=True)
class Control:
    """An inference-only change of the code on a trained model (no retraining).

    Attributes:
        name: identifier.
        label: text in the tables.
        kind: ``"perturb"`` (``perturb_groups(groups, value)``: a fraction of the points re-coloured to a random
            other group) or ``"intensity"`` (the code multiplied by ``value`` in (0, 1]).
        value: the fraction or the intensity.
    """

    name: str
    label: str
    kind: str
    value: float

    def __post_init__(self) -> None:
        if self.kind not in ("perturb", "intensity"):
            raise ValueError(f"control {self.name}: kind must be 'perturb' or 'intensity', got {self.kind!r}")
        if self.kind == "perturb" and not 0.0 <= self.value <= 1.0:
            raise ValueError(f"control {self.name}: a perturbation fraction must be in [0, 1], got {self.value}")
        if self.kind == "intensity" and not 0.0 < self.value <= 1.0:
            raise ValueError(f"control {self.name}: an intensity must be in (0, 1], got {self.value}")


VARIANTS: Tuple[Variant, ...] = (
    Variant("raw", "Raw input (no code, no shift)", "headline", code="none", fusion="none", plugin=None,
            multi_seed=True),
    Variant("rgbb_noshift", "Raw + RGBB, w/o shift module", "headline", plugin={"use_shift": False}, multi_seed=True),
    Variant("full", "Raw + RGBB + shift (full)", "headline", plugin={}, multi_seed=True, controls=True),
    Variant("random_code", "Random 4-colour code (same per-group counts)", "interface", code="random", plugin={},
            multi_seed=True),
    Variant("naive_fusion", "Naive post-encoder fusion (raw token + semantic token)", "interface", fusion="naive",
            plugin=None),
    Variant("no_ratio", "Full w/o ratio term (lambda_ratio = 0)", "components", plugin={"lambda_ratio": 0.0}),
    Variant("no_budget", "Full w/o budget term (lambda_budget = 0)", "components", plugin={"lambda_budget": 0.0}),
    Variant("no_entropy", "Full w/o entropy term (lambda_entropy = 0)", "components", plugin={"lambda_entropy": 0.0}),
    Variant("utonia_raw", "Utonia-like: raw input", "backbone", code="none", fusion="none", plugin=None,
            backbone="utonia"),
    Variant("utonia_full", "Utonia-like: raw + RGBB + shift", "backbone", plugin={}, backbone="utonia"),
)

DEFAULT_PERTURB_FRACTION = 0.3
DEFAULT_INTENSITIES = (0.75, 0.5, 0.25)


def default_controls(
    perturb_fraction: float = DEFAULT_PERTURB_FRACTION, intensities: Sequence[float] = DEFAULT_INTENSITIES
) -> Tuple[Control, ...]:
    """Colour perturbation of ``perturb_fraction`` of the points, and the intensity sweep (1.0 is the plain run)."""
    out = [Control("perturb", f"Colour perturbation ({perturb_fraction:.0%} of points re-coloured) +", "perturb",
                   float(perturb_fraction))]
    for s in intensities:
        if float(s) == 1.0:
            continue
        out.append(Control(f"intensity_{float(s):g}", f"Code intensity {float(s):.0%} +", "intensity", float(s)))
    return tuple(out)


def get_variants(names: Optional[Sequence[str]] = None) -> Tuple[Variant, ...]:
    """The registered variants in table order, or the named ones (unknown names raise, listing the known ones)."""
    if names is None:
        return VARIANTS
    known: Dict[str, Variant] = {v.name: v for v in VARIANTS}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown benchmark variants {unknown}; known: {sorted(known)}")
    return tuple(v for v in VARIANTS if v.name in set(names))
