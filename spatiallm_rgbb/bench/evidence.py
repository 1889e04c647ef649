"""The evidence report: one ``results.md`` + ``results.json`` from the parts the evidence runs wrote.

Parts, each in its own folder under the evidence root (``docs/bench/evidence``), each written by its own command:

============== ==================================== ===========================================================
folder         written by                           holds
============== ==================================== ===========================================================
``code_start`` ``benchmarks/code_start.py``         the code-start x plugin-lr sweep of the joint probe
``probe``      the bench probe (``run_probe``)      the mechanism probe with the package defaults, 3 seeds
``readout``    ``spatiallm-rgbb bench --readout``   tier 1: the structured read-out of the point tokens
``llm``        ``python -m spatiallm_rgbb.bench.llm`` tier 2: the LLM on fresh scenes (gate, then the arms)
``gpu``        ``benchmarks/evidence_gpu.py``       tiers 1-2 on a GPU, when one was lent
============== ==================================== ===========================================================

A missing part is reported as not run; nothing is invented. ``results.json`` keys: ``readout`` {variant: {metric:
{mean, std, seeds}}}, ``gate``, ``llm``, ``probe`` {target: {variant: {auc_mean, auc_std, seeds}}}, ``code_usage``
(the probe's per-variant code-usage readings and the sweep's), ``parts`` (which parts were found, their commands,
machines and wall times)::

    python -m spatiallm_rgbb.bench.evidence docs/bench/evidence
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

from .io import write_json, write_text

PARTS = {"code_start": "code_start/code_start.json", "probe": "probe/probe.json", "readout": "readout/readout.json",
         "llm": "llm/llm.json", "gpu": "gpu/evidence_gpu.json"}
PARTS_MD = {"code_start": "code_start/code_start.md", "readout": "readout/readout.md", "llm": "llm/llm.md",
            "gpu": "gpu/evidence_gpu.md"}
PROBE_VARIANTS = ("raw", "rgbb", "random_code", "rgbb_shift", "frozen_raw", "frozen_rgbb", "frozen_random_code")


def load_parts(root: Path) -> Dict[str, Any]:
    """``{part: its JSON}`` for every part found under ``root``."""
    out = {}
    for name, rel in PARTS.items():
        path = Path(root) / rel
        if path.is_file():
            out[name] = json.loads(path.read_text(encoding="utf-8"))
    return out


def probe_table(probe: Mapping[str, Any]) -> Dict[str, Any]:
    """``{target: {variant: {auc_mean, auc_std, ap_mean, ap_std, seeds}}}`` of a probe.json (no per-seed lists)."""
    out: Dict[str, Any] = {}
    for target, per in (probe.get("targets") or {}).items():
        out[target] = {v: {k: row.get(k) for k in ("auc_mean", "auc_std", "ap_mean", "ap_std", "seeds")}
                       for v, row in per.items()}
    return out


def assemble(root: Path) -> Dict[str, Any]:
    """The combined ``results.json`` content (module docstring)."""
    parts = load_parts(root)
    readout, llm, probe = parts.get("readout", {}), parts.get("llm", {}), parts.get("probe", {})
    sweep = parts.get("code_start", {})
    return {
        "readout": readout.get("readout"),
        "readout_floors": readout.get("floors"),
        "readout_honesty": readout.get("honesty"),
        "gate": llm.get("gate"),
        "llm": llm.get("llm"),
        "llm_floors": llm.get("floors"),
        "probe": probe_table(probe) if probe else None,
        "code_usage": {"probe": probe.get("code_usage"), "plugin_defaults": probe.get("plugin_defaults"),
                       "sweep": {lr: {arm: {k: row.get(k) for k in ("code_stem_norm", "code_stem_share")}
                                      for arm, row in arms.items()}
                                 for lr, arms in (sweep.get("table") or {}).items()}},
        "gpu": parts.get("gpu"),
        "parts": {name: {"found": name in parts, "file": PARTS[name], **_meta(parts.get(name))} for name in PARTS},
    }


def _meta(part: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    if not part:
        return {}
    meta = part.get("meta") or part.get("config") or {}
    keys = ("command", "machine", "wall_s", "wall_time_s", "device")
    found = {k: part.get(k) for k in keys if part.get(k) is not None}
    found.update({k: meta.get(k) for k in keys if isinstance(meta, Mapping) and meta.get(k) is not None})
    return found


def _fmt(x: Any, nd: int = 3) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _body(md_path: Path) -> str:
    """A part's markdown without its title line (headings pushed one level down)."""
    lines = md_path.read_text(encoding="utf-8").splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    return "\n".join(("#" + ln) if ln.startswith("#") else ln for ln in lines).strip()


def probe_markdown(table: Mapping[str, Any], usage: Mapping[str, Any]) -> List[str]:
    lines = ["| target | " + " | ".join(v for v in PROBE_VARIANTS if any(v in table.get(t, {}) for t in table)) + " |"]
    variants = [v for v in PROBE_VARIANTS if any(v in table.get(t, {}) for t in table)]
    lines.append("|---|" + "---|" * len(variants))
    for target, per in table.items():
        cells = []
        for v in variants:
            row = per.get(v) or {}
            m, s = row.get("auc_mean"), row.get("auc_std")
            cells.append(_fmt(m) + (f" ± {s:.3f}" if s is not None else ""))
        lines.append(f"| {target} | " + " | ".join(cells) + " |")
    if usage:
        lines += ["", "Code usage in the joint runs (mean over seeds; start -> end of training):", "",
                  "| variant | W_code norm | code share of the stem pre-activation |", "|---|---|---|"]
        for v, row in usage.items():
            lines.append(f"| {v} | {_fmt(row.get('code_stem_norm_start'))} -> {_fmt(row.get('code_stem_norm'))} | "
                         f"{_fmt(row.get('code_stem_share_start'))} -> {_fmt(row.get('code_stem_share'))} |")
    return lines


def markdown(root: Path, result: Mapping[str, Any], probe_cmd: str = "") -> str:
    root = Path(root)
    found = {k for k, v in result["parts"].items() if v["found"]}
    lines = ["# Evidence, second round: is the code used, and what does it change?", "",
             "Each part below was written by its own command (named in it) and is reassembled here by "
             "`python -m spatiallm_rgbb.bench.evidence docs/bench/evidence`. Parts not run say so.", ""]
    lines += ["## 1. The code columns' start and the plugin's learning rate (joint probe sweep)", ""]
    lines += [_body(root / PARTS_MD["code_start"]), ""] if "code_start" in found else ["Not run.", ""]
    lines += ["## 2. The mechanism probe with the package defaults", ""]
    if result.get("probe"):
        defaults = (result.get("code_usage") or {}).get("plugin_defaults") or {}
        lines += [f"Per-token held-out AUC (mean ± seed std) of door / window / furniture tokens; the wrapped variants "
                  f"train with the defaults a user gets ({', '.join(f'{k}={v}' for k, v in defaults.items())}). "
                  + (f"Command: `{probe_cmd}`." if probe_cmd else ""), ""]
        lines += probe_markdown(result["probe"], (result.get("code_usage") or {}).get("probe") or {})
        lines += ["", "![probe](plots/probe.png)", ""]
    else:
        lines += ["Not run.", ""]
    lines += ["## 3. Tier 1: a trained structured read-out of the point tokens (no LLM)", ""]
    lines += [_body(root / PARTS_MD["readout"]), ""] if "readout" in found else ["Not run.", ""]
    lines += ["## 4. Tier 2: an LLM that cannot memorise (fresh scenes every step)", ""]
    lines += [_body(root / PARTS_MD["llm"]), ""] if "llm" in found else ["Not run.", ""]
    lines += ["## 5. On a GPU", ""]
    if "gpu" in found:
        lines += [_body(root / PARTS_MD["gpu"]), ""]
    else:
        gpu_readme = root / "gpu" / "README.md"
        lines += ["Not run: no accelerator was lent to this session. "
                  + (f"The prepared command is in [gpu/README.md](gpu/README.md)." if gpu_readme.is_file() else ""), ""]
    return "\n".join(lines).rstrip() + "\n"


def write_report(root: Path, probe_cmd: str = "") -> Dict[str, Any]:
    """Assemble and write ``root/results.json``, ``root/results.md`` and ``root/plots/probe.png``."""
    from .plots import plot_probe

    root = Path(root)
    result = assemble(root)
    parts = load_parts(root)
    if "probe" in parts:
        (root / "plots").mkdir(parents=True, exist_ok=True)
        plot_probe(parts["probe"], root / "plots" / "probe.png")
    write_json(root / "results.json", result)
    write_text(root / "results.md", markdown(root, result, probe_cmd))
    return result


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spatiallm_rgbb.bench.evidence", description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path, help="the evidence folder (docs/bench/evidence)")
    ap.add_argument("--probe_command", default="", help="the command that wrote probe/ (quoted in the report)")
    args = ap.parse_args(argv)
    if not args.root.is_dir():
        ap.error(f"{args.root}: not a folder")
    result = write_report(args.root, args.probe_command)
    found = [k for k, v in result["parts"].items() if v["found"]]
    print(f"wrote {args.root / 'results.md'} and results.json; parts found: {found or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
