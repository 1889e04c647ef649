"""The mechanism probe: does the semantic code survive the encoder's pooling? (needs no LLM training)

Per point-token targets: does the token hold points of a door, of a window, of a furniture instance (any of the
voxels pooled into it). For each probe variant and seed, a seeded host's point encoder (identical weights per seed
across variants) and a linear read-out on its tokens are trained together for ``cfg.probe_steps`` steps (AdamW,
class-balanced binary cross-entropy, one training scene per step), then scored on held-out scenes by per-token
AUC and average precision (AP). Variants:

* ``raw``: SpatialLM's 9 input columns, host not wrapped;
* ``rgbb``: wrapped without the shift (``use_shift=False``): the code columns into the encoder stem;
* ``random_code``: as ``rgbb`` with each scene's groups randomly permuted over its points (same counts);
* ``rgbb_shift``: wrapped with the package defaults; the tokens read are those after the shift hook (the
  projector's input), so the routed shift's contribution is included.

Two modes. ``joint`` (above; ``cfg.probe_steps`` > 0) asks whether a trained encoder can carry the code through its
pooling. ``frozen`` (always, cheap) is a linear probe proper: the seeded encoder is frozen at its random
initialisation, the wrapped variants' code columns start like the stem's other input columns
(``RGBBConfig.code_init="linear"``: uniform, bound 1/sqrt(stem inputs)), and only the linear head is trained (full batch,
``FROZEN_HEAD_STEPS`` AdamW steps on the cached tokens): does a random encoder's pooling keep the code linearly
readable? Frozen rows are named ``frozen_<variant>`` (no ``rgbb_shift``: the shift starts at exactly zero).
Every (mode, variant, seed) is cached in ``probe/runs/`` and reused while the probe fingerprint matches.

Slices: ``thin`` (door / window tokens of openings whose width is at most the first quartile of that class's test
widths, against every negative token) and ``clutter`` (furniture tokens of scenes whose furniture count is at
least the third quartile). The encoder is trained here only to find out whether the information can pass the
pooling. :class:`ProbeTraining` sets the learning rates (encoder, plugin, head) and the code start; the bench uses
one shared rate (:meth:`ProbeTraining.from_bench`), the code-start sweep (``benchmarks/code_start.py``) varies them.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .. import RGBBConfig, get_plugin, is_wrapped, wrap
from ..codes import GROUP_NAMES
from ..data.preprocess import preprocess_point_cloud
from .config import BenchConfig
from .hosts import build_host
from .io import write_json
from ..train.optim import plugin_learning_rate
from .prepare import HOST_COLUMNS, data_dir_of, load_tokenizer, random_code_control, split_records
from .train import fmt as _round

PROBE_VARIANTS = ("raw", "rgbb", "random_code", "rgbb_shift")
PROBE_TARGETS = ("door", "window", "furniture")
FROZEN_VARIANTS = ("raw", "rgbb", "random_code")
FROZEN_HEAD_STEPS = 300
FROZEN_CODE_INIT = "linear"  # a frozen encoder never moves the code columns: they must start non-zero
_FURNITURE, _OPENING = GROUP_NAMES.index("furniture"), GROUP_NAMES.index("opening")
Log = Callable[[str], None]


# ============================================================================================== metrics
def auc_score(scores: np.ndarray, labels: np.ndarray) -> Optional[float]:
    """Area under the ROC curve (rank statistic, ties averaged); None without both classes."""
    labels = np.asarray(labels, dtype=bool)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores), dtype=np.float64)
    s = np.asarray(scores)[order]
    i = 0
    while i < len(s):  # average ranks over ties
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def average_precision(scores: np.ndarray, labels: np.ndarray) -> Optional[float]:
    """Average precision (mean precision at the rank of each positive); None without positives."""
    labels = np.asarray(labels, dtype=bool)
    if not labels.any():
        return None
    order = np.argsort(-np.asarray(scores), kind="mergesort")
    hits = labels[order]
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    return float(precision[hits].mean())


# ============================================================================================== targets
def point_kinds(points: np.ndarray, groups: np.ndarray, layout) -> Tuple[np.ndarray, np.ndarray]:
    """Per point: kind (0 none, 1 door, 2 window, 3 furniture) and opening index (-1 for none; doors first, then
    windows, as ``layout.doors + layout.windows``). An opening point goes to the opening whose rectangle (along the
    wall, up) it lies closest to, relative to its half sizes."""
    kinds = np.zeros(len(points), dtype=np.int64)
    opening = np.full(len(points), -1, dtype=np.int64)
    kinds[groups == _FURNITURE] = 3
    openings = list(layout.doors) + list(layout.windows)
    idx = np.flatnonzero(groups == _OPENING)
    if not openings or not len(idx):
        return kinds, opening
    p = np.asarray(points, dtype=np.float64)[idx]
    cost = np.full((len(idx), len(openings)), np.inf)
    for k, o in enumerate(openings):
        wall = layout.wall_of(o)
        if wall is None:
            continue
        d = np.array([wall.bx - wall.ax, wall.by - wall.ay], dtype=np.float64)
        d /= max(np.linalg.norm(d), 1e-9)
        du = (p[:, 0] - o.position_x) * d[0] + (p[:, 1] - o.position_y) * d[1]
        dn = np.abs(-(p[:, 0] - o.position_x) * d[1] + (p[:, 1] - o.position_y) * d[0])
        dz = p[:, 2] - o.position_z
        cost[:, k] = np.maximum(np.abs(du) / max(o.width / 2, 1e-3), np.abs(dz) / max(o.height / 2, 1e-3)) + dn
    best = np.argmin(cost, axis=1)
    opening[idx] = best
    kinds[idx] = np.where(best < len(layout.doors), 1, 2)
    return kinds, opening


def voxel_targets(record, cfg: BenchConfig) -> Dict[str, np.ndarray]:
    """Per voxel row of the host input (the dataset's rows): ``door`` / ``window`` / ``furniture`` (bool) and
    ``opening`` (a set-free encoding: the index of one opening among its points, -1 for none)."""
    kinds, opening = point_kinds(record.points, np.asarray(record.groups), record.layout)
    pre = preprocess_point_cloud(record.points, record.colors, groups=np.asarray(record.groups), num_bins=cfg.num_bins)
    m = len(pre.point_cloud)
    ok = pre.inverse >= 0
    out = {}
    for name, k in (("door", 1), ("window", 2), ("furniture", 3)):
        flag = np.zeros(m, dtype=bool)
        flag[pre.inverse[ok & (kinds == k)]] = True
        out[name] = flag
    op = np.full(m, -1, dtype=np.int64)
    sel = ok & (opening >= 0)
    op[pre.inverse[sel]] = opening[sel]
    out["opening"] = op
    return out


# ============================================================================================== token capture
class TokenCapture:
    """Hooks on a host: the projector's input (the point tokens, after the shift hook of a wrapped host) and the
    encoder's last stage output (its pooling chain maps every input row to its token). Call :meth:`remove`."""

    def __init__(self, model) -> None:
        self.tokens: Optional[torch.Tensor] = None
        self.points: List[Any] = []
        self._handles = [model.point_proj.register_forward_pre_hook(self._proj),
                         model.point_backbone.enc.register_forward_hook(self._enc)]

    def _proj(self, module, args):
        self.tokens = args[0]

    def _enc(self, module, args, output):
        self.points.append(output)

    def reset(self) -> None:
        self.tokens, self.points = None, []

    def token_of_row(self, n_rows: int) -> torch.Tensor:
        """(n_rows,) token index of each input row, from the encoder call over all ``n_rows`` rows (on the encoder's
        device: CUDA-safe)."""
        for point in self.points:
            chain = [point]
            while "pooling_parent" in chain[-1].keys():
                chain.append(chain[-1]["pooling_parent"])
            if chain[-1]["feat"].shape[0] != n_rows or point["feat"].shape[0] != self.tokens.shape[0]:
                continue
            index = torch.arange(n_rows, device=point["feat"].device)
            for p in reversed(chain[:-1]):
                index = p["pooling_inverse"].to(index.device)[index]
            return index
        raise RuntimeError(f"no encoder call over all {n_rows} input rows with {self.tokens.shape[0]} tokens")

    def remove(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []


def token_labels(token_of_row: torch.Tensor, n_tokens: int, voxel: Mapping[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """Per token: each target (any of its rows) and the set of openings it holds (as a list of arrays)."""
    t = token_of_row.cpu().numpy()
    out = {}
    for name in PROBE_TARGETS:
        flag = np.zeros(n_tokens, dtype=bool)
        flag[t[voxel[name]]] = True
        out[name] = flag
    op = voxel["opening"]
    out["openings"] = [np.unique(op[(t == k) & (op >= 0)]) for k in range(n_tokens)]
    return out


# ============================================================================================== scenes
def true_and_random_rows(loaded, cfg: BenchConfig, control: Callable[[np.ndarray, int], np.ndarray], index: int):
    """A loaded record preprocessed twice: with its true groups and with the random-code control's groups (the
    same voxel rows, only the code columns differ; raises if they do not)."""
    groups = np.asarray(loaded.groups)
    pre = preprocess_point_cloud(loaded.points, loaded.colors, groups=groups, num_bins=cfg.num_bins)
    rnd = preprocess_point_cloud(loaded.points, loaded.colors, groups=control(groups, index), num_bins=cfg.num_bins)
    if not np.array_equal(pre.point_cloud[:, :HOST_COLUMNS], rnd.point_cloud[:, :HOST_COLUMNS]):
        raise RuntimeError(f"scene {loaded.scene_id}: the random code changed the voxel rows")
    return pre, rnd


def probe_scenes(records: Sequence, cfg: BenchConfig, split: str) -> List[Dict[str, Any]]:
    """Per scene: host rows with the true code (``rows``), with a random code (``rows_random``), voxel targets,
    and the scene's furniture count and opening widths (for the slices)."""
    control = random_code_control(split)
    out = []
    for index, rec in enumerate(records):
        loaded = rec.load()
        pre, rnd = true_and_random_rows(loaded, cfg, control, index)
        lay = loaded.layout
        out.append({"id": rec.scene_id, "rows": torch.as_tensor(pre.point_cloud, dtype=torch.float32),
                    "rows_random": torch.as_tensor(rnd.point_cloud, dtype=torch.float32),
                    "voxel": voxel_targets(loaded, cfg), "num_furniture": len(lay.bboxes),
                    "widths": [float(o.width) for o in list(lay.doors) + list(lay.windows)],
                    "num_doors": len(lay.doors)})
    return out


@dataclass(frozen=True)
class ProbeTraining:
    """How a joint probe trains (the code-start sweep varies these; the bench uses :meth:`from_bench`).

    Attributes:
        host_lr: learning rate of the host's encoder parameters.
        head_lr: learning rate of the linear read-out (the consumer of the tokens).
        plugin_lr: learning rate of the plugin's parameters (code columns, shift); None: the config's rule
            (:func:`spatiallm_rgbb.train.plugin_learning_rate` with ``host_lr``).
        code_init: ``RGBBConfig.code_init`` of the wrapped variants (None: the config's default).
        log_every: steps between the recorded ``W_code`` norm / code-share values (0: none).
        train_code_stem: ``RGBBConfig.train_code_stem`` of the wrapped variants (True / False / "auto"; None: the
            config's default).
        encoder_state: a ``point_backbone`` state dict loaded into the seeded host before wrapping (a pretrained
            encoder; None: the seeded random one).
        freeze_encoder: ``requires_grad=False`` on every ``point_backbone`` parameter before wrapping (SpatialLM's
            frozen-tower recipes freeze, then the plugin is attached): only the head and the plugin train.
        keep_model: the result also holds ``model`` (trained) and ``start_state`` (the ``point_backbone`` and
            plugin state dicts, cloned, before the first step).
        prototype_grad: ``RGBBConfig.prototype_grad`` of the wrapped variants ("auto" / "always" / "never": whether
            the class-filtered passes run with autograd; None: the config's default).
    """

    host_lr: float
    head_lr: float
    plugin_lr: Optional[float] = None
    code_init: Optional[str] = None
    log_every: int = 0
    train_code_stem: Optional[Any] = None
    encoder_state: Optional[Mapping[str, torch.Tensor]] = None
    freeze_encoder: bool = False
    keep_model: bool = False
    prototype_grad: Optional[str] = None

    @classmethod
    def from_bench(cls, cfg: BenchConfig) -> "ProbeTraining":
        """The bench's probe: encoder and head at ``cfg.probe_learning_rate``, the plugin at its config's rate (the
        defaults a user gets: ``RGBBConfig.plugin_lr``), the default code start."""
        lr = float(cfg.probe_learning_rate)
        return cls(host_lr=lr, head_lr=lr, log_every=max(1, int(cfg.probe_steps) // 5))


def _probe_model(variant: str, tokenizer, cfg: BenchConfig, seed: int, code_init: Optional[str] = None,
                 train_code_stem: Optional[Any] = None, encoder_state: Optional[Mapping[str, torch.Tensor]] = None,
                 freeze_encoder: bool = False, prototype_grad: Optional[str] = None):
    model = build_host("sonata", tokenizer, cfg, seed)
    if encoder_state is not None:
        model.point_backbone.load_state_dict(encoder_state)
    if freeze_encoder:
        model.point_backbone.requires_grad_(False)
    torch.manual_seed(seed + 200_003)
    start = {} if code_init is None else {"code_init": code_init}
    if train_code_stem is not None:
        start["train_code_stem"] = train_code_stem
    if prototype_grad is not None:
        start["prototype_grad"] = prototype_grad
    if variant in ("rgbb", "random_code"):
        wrap(model, RGBBConfig(use_shift=False, **start))
    elif variant == "rgbb_shift":
        wrap(model, RGBBConfig(**start))
    elif variant != "raw":
        raise ValueError(f"unknown probe variant {variant!r}; expected one of {PROBE_VARIANTS}")
    return model


def _tokens(model, capture: TokenCapture, ids: torch.Tensor, scene: Mapping[str, Any], variant: str):
    rows = scene["rows_random"] if variant == "random_code" else scene["rows"]
    if variant == "raw":
        rows = rows[:, :HOST_COLUMNS]
    capture.reset()
    model(input_ids=ids, point_clouds=rows[None])
    tokens = capture.tokens
    return tokens, capture.token_of_row(rows.shape[0])


def _probe_optimizer(model, head: torch.nn.Module, training: ProbeTraining) -> torch.optim.Optimizer:
    """AdamW over the encoder (host lr), the plugin (its own lr) and the head (head lr); no weight decay."""
    groups = [{"params": [p for p in model.point_backbone.parameters() if p.requires_grad], "lr": training.host_lr},
              {"params": list(head.parameters()), "lr": training.head_lr}]
    if is_wrapped(model):
        plugin = get_plugin(model)
        lr = training.plugin_lr if training.plugin_lr is not None else plugin_learning_rate(plugin.config,
                                                                                              training.host_lr)
        groups.append({"params": [p for p in plugin.parameters() if p.requires_grad], "lr": lr})
    return torch.optim.AdamW(groups, weight_decay=0.0)


def train_probe(variant: str, seed: int, train: Sequence, test: Sequence, tokenizer, cfg: BenchConfig,
                training: Optional[ProbeTraining] = None) -> Dict[str, Any]:
    """Train encoder (+ plugin) + linear read-out for one (variant, seed); per-token scores and labels on ``test``.

    ``training`` (default :meth:`ProbeTraining.from_bench`) sets the learning rates and the code start. With
    ``training.log_every`` the result's ``code_usage`` lists ``{step, code_stem_norm, code_stem_share}``;
    ``train_s`` / ``train_cpu_s``: wall / process CPU seconds of the training loop."""
    training = training or ProbeTraining.from_bench(cfg)
    torch.set_num_threads(int(cfg.threads))
    model = _probe_model(variant, tokenizer, cfg, seed, training.code_init, training.train_code_stem,
                         training.encoder_state, training.freeze_encoder, training.prototype_grad)
    capture = TokenCapture(model)
    ids = tokenizer("<|point_start|><|point_pad|><|point_end|>", add_special_tokens=False,
                    return_tensors="pt")["input_ids"]
    torch.manual_seed(seed + 300_007)
    head = torch.nn.Linear(model.point_proj.in_features if hasattr(model.point_proj, "in_features")
                           else model.point_proj[0].in_features, len(PROBE_TARGETS))
    params = list(model.point_backbone.parameters()) + list(head.parameters())
    if is_wrapped(model):
        params += list(get_plugin(model).parameters())
    opt = _probe_optimizer(model, head, training)
    pos = np.array([[s["voxel"][t].mean() for t in PROBE_TARGETS] for s in train]).mean(axis=0)
    pos_weight = torch.tensor(np.clip((1 - pos) / np.maximum(pos, 1e-4), 1.0, 100.0), dtype=torch.float32)
    start_state = None
    if training.keep_model:
        start_state = {"point_backbone": {k: v.detach().clone() for k, v in model.point_backbone.state_dict().items()},
                       "plugin": ({k: v.detach().clone() for k, v in get_plugin(model).state_dict().items()}
                                  if is_wrapped(model) else {})}
    t0, c0 = time.perf_counter(), time.process_time()
    model.train()
    losses, usage = [], []
    for step in range(int(cfg.probe_steps)):
        scene = train[step % len(train)]
        tokens, tok_of_row = _tokens(model, capture, ids, scene, variant)
        if training.log_every and step % training.log_every == 0 and is_wrapped(model):
            usage.append(_code_usage(model, step))
        lab = token_labels(tok_of_row, tokens.shape[0], scene["voxel"])
        y = torch.as_tensor(np.stack([lab[t] for t in PROBE_TARGETS], axis=1), dtype=torch.float32)
        loss = F.binary_cross_entropy_with_logits(head(tokens.float()), y, pos_weight=pos_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        losses.append(float(loss.detach()))
    train_s, train_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    model.eval()
    per_scene = []
    with torch.no_grad():
        for scene in test:
            tokens, tok_of_row = _tokens(model, capture, ids, scene, variant)
            per_scene.append((torch.sigmoid(head(tokens.float())).numpy(),
                              token_labels(tok_of_row, tokens.shape[0], scene["voxel"])))
    if training.log_every and is_wrapped(model):
        _tokens(model, capture, ids, train[0], variant)
        usage.append(_code_usage(model, int(cfg.probe_steps)))
    capture.remove()
    out = {"per_scene": per_scene, "train_s": train_s, "train_cpu_s": train_cpu_s,
           "final_loss": float(np.mean(losses[-20:])) if losses else None, "code_usage": usage}
    if training.keep_model:
        out.update(model=model, start_state=start_state)
    return out


def _code_usage(model, step: int) -> Dict[str, float]:
    """The plugin's code-usage reading of the last forward (``CallState.code_usage``) at ``step``."""
    got = get_plugin(model).state.code_usage
    return {"step": int(step), **{k: float(v) for k, v in got.items()}}


def score_probe(per_scene: Sequence, test: Sequence) -> Dict[str, Dict[str, Optional[float]]]:
    """AUC / AP per target over all test tokens, plus the ``thin`` and ``clutter`` slices (module docstring)."""
    scores = np.concatenate([s for s, _ in per_scene])
    out: Dict[str, Dict[str, Optional[float]]] = {}
    for j, t in enumerate(PROBE_TARGETS):
        y = np.concatenate([lab[t] for _, lab in per_scene])
        out[t] = {"auc": auc_score(scores[:, j], y), "ap": average_precision(scores[:, j], y)}
    for j, t in ((0, "door"), (1, "window")):
        widths = [(w, k < sc["num_doors"]) for sc in test for k, w in enumerate(sc["widths"])]
        mine = [w for w, is_door in widths if is_door == (t == "door")]
        if not mine:
            continue
        q1 = float(np.quantile(mine, 0.25))
        ys, ss = [], []
        for (sc_scores, lab), sc in zip(per_scene, test):
            thin = {k for k, w in enumerate(sc["widths"]) if (k < sc["num_doors"]) == (t == "door") and w <= q1}
            pos = np.array([bool(thin.intersection(o.tolist())) for o in lab["openings"]], dtype=bool)
            keep = pos | ~lab[t]
            ys.append(pos[keep])
            ss.append(sc_scores[keep, j])
        y, s = np.concatenate(ys), np.concatenate(ss)
        out[f"{t}_thin"] = {"auc": auc_score(s, y), "ap": average_precision(s, y)}
    q3 = float(np.quantile([sc["num_furniture"] for sc in test], 0.75))
    sel = [i for i, sc in enumerate(test) if sc["num_furniture"] >= q3]
    if sel:
        y = np.concatenate([per_scene[i][1]["furniture"] for i in sel])
        s = np.concatenate([per_scene[i][0][:, 2] for i in sel])
        out["furniture_clutter"] = {"auc": auc_score(s, y), "ap": average_precision(s, y)}
    return out


def _mean_std(values: Sequence[Optional[float]]) -> Tuple[Optional[float], Optional[float]]:
    vals = [v for v in values if v is not None]
    if not vals:
        return None, None
    return float(np.mean(vals)), (float(np.std(vals, ddof=1)) if len(vals) > 1 else None)


def summarize_probe(runs: Mapping[Tuple[str, int], Mapping[str, Any]]) -> Dict[str, Any]:
    """``{target: {variant: {auc_mean, auc_std, ap_mean, ap_std, seeds, auc, ap}}}`` over the seeds."""
    out: Dict[str, Any] = {}
    targets = sorted({t for r in runs.values() for t in r["scores"]}, key=lambda t: (t not in PROBE_TARGETS, t))
    for t in targets:
        out[t] = {}
        for v in PROBE_VARIANTS + tuple(f"frozen_{x}" for x in FROZEN_VARIANTS):
            mine = [(s, r["scores"].get(t, {})) for (vv, s), r in sorted(runs.items()) if vv == v]
            if not mine:
                continue
            auc = [m.get("auc") for _, m in mine]
            ap = [m.get("ap") for _, m in mine]
            (am, asd), (pm, psd) = _mean_std(auc), _mean_std(ap)
            out[t][v] = {"auc_mean": am, "auc_std": asd, "ap_mean": pm, "ap_std": psd,
                         "seeds": [s for s, _ in mine], "auc": auc, "ap": ap}
    return out


def frozen_probe(variant: str, seed: int, train: Sequence, test: Sequence, tokenizer, cfg: BenchConfig) -> Dict[str, Any]:
    """The frozen-encoder linear probe of one (variant, seed) (module docstring); same return as :func:`train_probe`."""
    torch.set_num_threads(int(cfg.threads))
    model = _probe_model(variant, tokenizer, cfg, seed, code_init=FROZEN_CODE_INIT)
    model.eval()
    capture = TokenCapture(model)
    ids = tokenizer("<|point_start|><|point_pad|><|point_end|>", add_special_tokens=False,
                    return_tensors="pt")["input_ids"]
    t0 = time.perf_counter()

    def collect(scenes):
        out = []
        with torch.no_grad():
            for scene in scenes:
                tokens, tok_of_row = _tokens(model, capture, ids, scene, variant)
                out.append((tokens.float().clone(), token_labels(tok_of_row, tokens.shape[0], scene["voxel"])))
        return out

    tr, te = collect(train), collect(test)
    capture.remove()
    x = torch.cat([t for t, _ in tr])
    mean, std = x.mean(0), x.std(0) + 1e-6
    y = torch.as_tensor(np.concatenate([np.stack([lab[t] for t in PROBE_TARGETS], 1) for _, lab in tr]), dtype=torch.float32)
    pos = y.mean(0).clamp_min(1e-4)
    torch.manual_seed(seed + 300_007)
    head = torch.nn.Linear(x.shape[1], len(PROBE_TARGETS))
    opt = torch.optim.AdamW(head.parameters(), lr=1e-2, weight_decay=1e-3)
    xn = (x - mean) / std
    for _ in range(FROZEN_HEAD_STEPS):
        loss = F.binary_cross_entropy_with_logits(head(xn), y, pos_weight=((1 - pos) / pos).clamp(1.0, 100.0))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        per_scene = [(torch.sigmoid(head((t - mean) / std)).numpy(), lab) for t, lab in te]
    return {"per_scene": per_scene, "train_s": time.perf_counter() - t0, "final_loss": float(loss.detach())}


def _cached_run(out: Path, cfg: BenchConfig, name: str, compute: Callable[[], Dict[str, Any]]) -> Dict[str, Any]:
    path = out / "runs" / f"{name.replace('/', '_')}.json"
    if path.is_file():
        data = json.loads(path.read_text())
        if data.get("probe_fingerprint") == cfg.probe_fingerprint():
            return data
    data = {"probe_fingerprint": cfg.probe_fingerprint(), **compute()}
    write_json(path, data)
    return data


def _probe_data(cfg: BenchConfig):
    """(tokenizer, train scenes, test scenes) of the probe."""
    root = data_dir_of(cfg)
    tokenizer = load_tokenizer(Path(cfg.out_dir))
    train = probe_scenes(split_records(root, "train", cfg.probe_train_scenes), cfg, "train")
    test = probe_scenes(split_records(root, "test", cfg.probe_test_scenes), cfg, "test")
    return tokenizer, train, test


def _compute_run(mode: str, variant: str, seed: int, train: Sequence, test: Sequence, tokenizer,
                 cfg: BenchConfig) -> Dict[str, Any]:
    """Train (or fit, frozen) and score one (mode, variant, seed): the cached run's content."""
    if mode == "frozen":
        res = frozen_probe(variant, seed, train, test, tokenizer, cfg)
    else:
        res = train_probe(variant, seed, train, test, tokenizer, cfg)
    labs = [lab for _, lab in res["per_scene"]]
    return {"scores": score_probe(res["per_scene"], test), "train_s": res["train_s"],
            "final_loss": res["final_loss"], "tokens_per_scene": float(np.mean([len(b["door"]) for b in labs])),
            "token_positive_rate": {t: float(np.mean(np.concatenate([b[t] for b in labs]))) for t in PROBE_TARGETS},
            "code_usage": res.get("code_usage", [])}


_WORKER_DATA: Dict[str, Any] = {}


def _pool_run(job: Tuple[BenchConfig, str, str, int]) -> None:
    """A worker process's share of :func:`run_probe` (loads the scenes once per process, writes the cache)."""
    cfg, mode, variant, seed = job
    if "data" not in _WORKER_DATA:
        _WORKER_DATA["data"] = _probe_data(cfg)
    tokenizer, train, test = _WORKER_DATA["data"]
    key = variant if mode == "joint" else f"frozen_{variant}"
    _cached_run(Path(cfg.out_dir) / "probe", cfg, f"{key}_seed{seed}",
                lambda: _compute_run(mode, variant, seed, train, test, tokenizer, cfg))


def run_probe(cfg: BenchConfig, log: Log = print) -> Dict[str, Any]:
    """The probe (module docstring): ``frozen`` over :data:`FROZEN_VARIANTS` and, with ``cfg.probe_steps`` > 0,
    ``joint`` over :data:`PROBE_VARIANTS`, x ``cfg.probe_seeds``; finished runs are reused from ``probe/runs/``;
    with ``cfg.jobs`` > 1 the joint runs train in that many spawned processes. Writes ``probe/probe.json`` and
    returns its content."""
    out = Path(cfg.out_dir) / "probe"
    t0 = time.perf_counter()
    tokenizer, train, test = _probe_data(cfg)
    plan = [("frozen", v, s) for s in cfg.probe_seeds for v in FROZEN_VARIANTS]
    if cfg.probe_steps > 0:
        plan += [("joint", v, s) for s in cfg.probe_seeds for v in PROBE_VARIANTS]
    if int(cfg.jobs) > 1:
        import multiprocessing as mp

        joint = [(cfg, m, v, s) for m, v, s in plan if m == "joint"]
        with mp.get_context("spawn").Pool(min(int(cfg.jobs), max(1, len(joint)))) as pool:
            pool.map(_pool_run, joint, chunksize=1)
    runs: Dict[Tuple[str, int], Dict[str, Any]] = {}
    for mode, variant, seed in plan:
        key = variant if mode == "joint" else f"frozen_{variant}"
        runs[(key, seed)] = r = _cached_run(out, cfg, f"{key}_seed{seed}", lambda mode=mode, variant=variant, seed=seed:
                                            _compute_run(mode, variant, seed, train, test, tokenizer, cfg))
        door = r["scores"]["door"]
        log(f"[probe {key} seed {seed}] door AUC {_round(door['auc'])} AP {_round(door['ap'])}")
    first = next(iter(runs.values()))
    result = {"probe_fingerprint": cfg.probe_fingerprint(), "targets": summarize_probe(runs), "config": {k: getattr(cfg, k) for k in (
        "probe_steps", "probe_seeds", "probe_learning_rate", "probe_train_scenes", "probe_test_scenes")},
              "plugin_defaults": _plugin_defaults(),
              "code_usage": summarize_code_usage(runs),
              "frozen_head_steps": FROZEN_HEAD_STEPS, "num_train_scenes": len(train), "num_test_scenes": len(test),
              "tokens_per_scene_mean": first.get("tokens_per_scene"), "positive_rate": first.get("token_positive_rate"),
              "wall_time_s": time.perf_counter() - t0,
              "runs": {f"{v}/seed{s}": r for (v, s), r in runs.items()}}
    write_json(out / "probe.json", result)
    return result


def _plugin_defaults() -> Dict[str, Any]:
    """The RGBBConfig defaults the probe's wrapped variants train with (code start, plugin lr)."""
    d = RGBBConfig()
    return {"code_init": d.code_init, "plugin_lr": d.plugin_lr, "plugin_lr_ratio": d.plugin_lr_ratio}


def summarize_code_usage(runs: Mapping[Tuple[str, int], Mapping[str, Any]]) -> Dict[str, Any]:
    """``{variant: {code_stem_norm_start, code_stem_norm, code_stem_share_start, code_stem_share, seeds}}``: the
    recorded code usage at the first and the last reading, mean over seeds (joint runs of wrapped variants)."""
    out: Dict[str, Any] = {}
    for (variant, seed), r in sorted(runs.items()):
        usage = r.get("code_usage") or []
        if not usage:
            continue
        row = out.setdefault(variant, {"seeds": [], "first": [], "last": []})
        row["seeds"].append(seed)
        row["first"].append(usage[0])
        row["last"].append(usage[-1])
    for variant, row in out.items():
        first, last = row.pop("first"), row.pop("last")
        for key in ("code_stem_norm", "code_stem_share"):
            row[f"{key}_start"] = float(np.mean([u[key] for u in first]))
            row[key] = float(np.mean([u[key] for u in last]))
        row["steps"] = int(last[0]["step"])
    return out


def load_probe(cfg: BenchConfig) -> Optional[Dict[str, Any]]:
    """The finished probe of this config (``probe/probe.json`` with a matching probe fingerprint), or None."""
    path = Path(cfg.out_dir) / "probe" / "probe.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return data if data.get("probe_fingerprint") == cfg.probe_fingerprint() else None
