"""Benchmark report: ``results.json``, ``results.md`` and PNGs (a bar chart per metric, the control-strength curve).

Statistics live in :mod:`.stats` (rows over seeds, paired comparisons), the text in :mod:`.markdown`, the figures in
:mod:`.plots`; ``results.json`` carries ``rows``, ``honesty``, ``gate``, ``probe``, ``calibration`` and ``floors`` beside the raw
task results.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Mapping, Optional

from .io import write_json, write_text
from .markdown import render_markdown
from .plots import plot_calibration, plot_control_curve, plot_metric_bars, plot_probe
from .stats import ALL_METRICS, aggregate, code_sensitivity, compare, honesty

__all__ = ["aggregate", "code_sensitivity", "compare", "honesty", "write_report"]


# ============================================================================================== entry
def write_report(bench: Mapping[str, Any], out_dir, command: Optional[str] = None) -> Dict[str, str]:
    """Write ``results.json``, ``results.md`` and ``plots/*.png`` under ``out_dir``; returns their paths."""
    out = Path(out_dir)
    plots_dir = out / "plots"
    plots_dir.mkdir(parents=True, exist_ok=True)
    rows = aggregate(bench)
    checks = honesty(rows)
    bars = {}
    for m, _ in ALL_METRICS:
        p = plot_metric_bars(rows, m, plots_dir / f"{m.replace('@', '_at_')}.png")
        if p:
            bars[m] = str(Path(p).relative_to(out))
    curve = plot_control_curve(rows, plots_dir / "control_strength.png")
    probe_png = plot_probe(bench.get("probe") or {}, plots_dir / "probe.png")
    cal_png = plot_calibration(bench.get("calibration") or {}, plots_dir / "calibration.png")
    plots = {"bars": bars, "control_curve": str(Path(curve).relative_to(out)) if curve else None,
             "probe": str(Path(probe_png).relative_to(out)) if probe_png else None,
             "calibration": str(Path(cal_png).relative_to(out)) if cal_png else None}
    if command is None:
        command = bench.get("command")
    md = render_markdown(bench, rows, checks, plots, command)
    write_text(out / "results.md", md + "\n")
    payload = {k: v for k, v in bench.items() if k != "report"}
    probe = bench.get("probe") or {}
    payload["probe"] = probe.get("targets") if "targets" in probe else probe or None
    payload["probe_details"] = {k: v for k, v in probe.items() if k != "targets"} or None
    payload.update({"rows": rows, "honesty": checks, "code_sensitivity": code_sensitivity(rows), "plots": plots})
    write_json(out / "results.json", payload)
    return {"markdown": str(out / "results.md"), "json": str(out / "results.json"), "plots": str(plots_dir)}
