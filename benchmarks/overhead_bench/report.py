"""Reporting: machine description, the PNG of the paired ratios, the text summary."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
import transformers

from .constants import APPROX_PREFIX, OPS
from .stats import format_spread


def machine_info(threads: int, device: str) -> Dict[str, Any]:
    """CPU model, cores, library versions, torch threads, device and load average."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass

    info = {
        "cpu_model": cpu,
        "logical_cores": os.cpu_count(),
        "affinity_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "numpy": np.__version__,
        "torch_threads": int(threads),
        "device": device,
        "cuda_device": torch.cuda.get_device_name(0) if device.startswith("cuda") and torch.cuda.is_available() else None,
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        info["memory_total_gib"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return info


_VARIANT_STYLE = {"auto": ("-", "o"), "separate": ("--", "s"), "nograd": ("-.", "P"), "codefrozen": ("-.", "X")}
_OP_MARKER = {"prefill": "o", "train_frozen": "s", "train_full": "D"}
_APPROX_MARKERS = "^v<>*h"


def _approx_budget(v: str) -> int:
    try:
        return int(v[len(APPROX_PREFIX):])
    except ValueError:
        return 0


def plot(results: Sequence[Dict[str, Any]], path: Path, basis: str = "cpu") -> None:
    """PNG: median paired ratio (IQR bars) against point count, one panel per measured quantity.

    Colour = host / encoder, line style and marker = variant (peak memory: marker = operation); one legend for the
    whole figure, outside the panels, so no legend covers data. The grey line at 1 is the unwrapped host.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    t, e = ("cpu_s", "encoder_cpu_s") if basis == "cpu" else ("wall_s", "encoder_wall_s")
    panels = [(f"encoder side ({basis} time; prefill)", ("prefill",), e), (f"prefill forward ({basis} time)", ("prefill",), t),
              (f"train step, frozen encoder ({basis} time)", ("train_frozen",), t),
              (f"train step, trained encoder ({basis} time)", ("train_full",), t),
              ("peak memory, prefill o / train frozen s / train full D", OPS, "peak_bytes"),
              ("approximate prototypes (1.0 = exact)", ("prefill",), None)]
    fig, axes = plt.subplots(2, 3, figsize=(17, 9))
    colors: Dict[str, str] = {}
    styles: Dict[str, tuple] = {}  # variant -> (ls, marker), for the legend
    has_floor = False
    approx = sorted({v for case in results for r in case["rows"] for v in r["variants"] if v.startswith(APPROX_PREFIX)},
                    key=_approx_budget)
    style_of = dict(_VARIANT_STYLE, **{v: (":", _APPROX_MARKERS[i % len(_APPROX_MARKERS)]) for i, v in enumerate(approx)})
    for ax, (title, ops, fld) in zip(axes.flat, panels):
        for case in results:
            name = f"{case['host']}/{case['encoder']}"
            color = colors.setdefault(name, f"C{len(colors)}")
            for op in ops:
                rows = sorted((r for r in case["rows"] if r["op"] == op), key=lambda r: r["n_points"])
                if not rows:
                    continue
                variants = [v for v in rows[0]["variants"] if v != "unwrapped"]
                if fld == "peak_bytes":
                    variants = ["auto"]
                elif fld == t and op == "prefill":
                    variants = [v for v in variants if not v.startswith(APPROX_PREFIX)]
                for v in variants:
                    xs, ys, lo, hi = [], [], [], []
                    for r in rows:
                        if fld is None:
                            agree = r["prototypes"].get(v)
                            if agree is None or not v.startswith(APPROX_PREFIX):
                                continue
                            xs.append(r["n_points"]), ys.append(agree["cosine_min"]), lo.append(0), hi.append(0)
                            continue
                        s = r["ratios"].get(v, {}).get(fld, {})
                        if s.get("median") is None:
                            continue
                        xs.append(r["n_points"]), ys.append(s["median"])
                        lo.append(s["median"] - s["q1"]), hi.append(s["q3"] - s["median"])
                    if not xs:
                        continue
                    ls, marker = style_of.get(v, (":", "x"))
                    if fld == "peak_bytes":
                        marker = _OP_MARKER[op]
                    else:
                        styles.setdefault(v, (ls, marker))
                    ax.errorbar(xs, ys, yerr=[lo, hi], ls=ls, marker=marker, color=color, capsize=3, ms=4)
                if fld == e:
                    has_floor = True
                    ax.plot([r["n_points"] for r in rows], [r["floor"] for r in rows], color=color, lw=4, alpha=0.25)
        if fld is None:
            ax.axhline(0.99, color="red", lw=0.8, ls="--")
            ax.set_ylabel("min prototype cosine to exact")
        else:
            ax.axhline(1.0, color="grey", lw=1.0)
            ax.set_ylabel("wrapped / unwrapped (median, IQR)")
        ax.set_title(title, fontsize=10)
        ax.set_xscale("log")
        ticks = sorted({r["n_points"] for case in results for r in case["rows"]})
        ax.set_xticks(ticks, [f"{n // 1000}k" if n >= 1000 else str(n) for n in ticks])
        ax.minorticks_off()
        ax.set_xlabel("points")
        ax.grid(alpha=0.3)
    handles = [Line2D([], [], color=c, lw=3, label=n) for n, c in colors.items()]
    handles += [Line2D([], [], color="black", ls=ls, marker=m, ms=5, label=v)
                for v, (ls, m) in sorted(styles.items(), key=lambda kv: (kv[0] in approx, _approx_budget(kv[0])))]
    if has_floor:
        handles.append(Line2D([], [], color="grey", lw=4, alpha=0.25, label="floor 1 + f (encoder side)"))
    handles += [Line2D([], [], color="grey", lw=1.0, label="1 = unwrapped host"),
                Line2D([], [], color="red", lw=0.8, ls="--", label="cosine 0.99 (approx. target)")]
    fig.legend(handles=handles, loc="center left", bbox_to_anchor=(0.855, 0.5), fontsize=9, frameon=False,
               title="colour: host/encoder\nstyle: variant", title_fontsize=9)
    fig.tight_layout(rect=(0, 0, 0.85, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fmt_bytes(n: Optional[float]) -> str:
    return "n/a" if n is None else f"{n / 2**20:.0f} MiB"


def summary_lines(report: Dict[str, Any]) -> List[str]:
    """Human-readable tables: median paired ratio [IQR] per case, row and variant, then the targets."""
    m = report["machine"]
    lines = [f"machine: {m['cpu_model']}, {m['logical_cores']} cores, torch {m['torch']}, {m['torch_threads']} "
             f"thread(s), device {m['device']}; load average {m.get('load_average_at_start')} -> "
             f"{m.get('load_average_at_end')}",
             f"{'host/encoder':<21}{'N':>7}{'f':>6}{'op':>13}{'variant':>13}  {'cpu':<21}{'wall':<21}"
             f"{'encoder cpu':<21}{'encoder wall':<21}{'peak':<21}{'unwrapped cpu / peak':<22}"]
    for case in report["results"]:
        for row in case["rows"]:
            u_cpu = float(np.median([r["unwrapped"]["cpu_s"] for r in row["repeats"]]))
            u_peak = np.median([r["unwrapped"]["peak_bytes"] or 0 for r in row["repeats"]])
            for v, s in row["ratios"].items():
                lines.append(f"{case['host'] + '/' + case['encoder']:<21}{row['n_points']:>7}"
                             f"{row['foreground_fraction']:>6.2f}{row['op']:>13}{v:>13}  {format_spread(s['cpu_s']):<21}"
                             f"{format_spread(s['wall_s']):<21}{format_spread(s['encoder_cpu_s']):<21}{format_spread(s['encoder_wall_s']):<21}"
                             f"{format_spread(s['peak_bytes']):<21}{u_cpu:.1f} s / {_fmt_bytes(u_peak)}")
            for v, agree in row["prototypes"].items():
                lines.append(f"{'':<47}prototypes {v}: cosine min {agree['cosine_min']:.5f}, max |diff| "
                             f"{agree['max_abs_diff']:.2e} (exact prototypes of different groups: cosine up to "
                             f"{row.get('exact_cross_group_cosine_max') or 0:.4f})")
    for basis, targets in report["targets"].items():
        lines.append("")
        lines.append(f"targets ({basis} basis): {sum(t['met'] for t in targets)}/{len(targets)} met")
        for t in targets:
            extra = f"  cosine {t['cosine_min']:.4f}" if t.get("cosine_min") is not None else ""
            extra += f"  = {t['ratio_to_floor']:.3f} x floor {t['floor']:.3f}" if "floor" in t else ""
            if "encoder_share" in t:
                extra += (f"  (encoder share of the unwrapped prefill {t['encoder_share']:.2f}: exact-mode floor "
                          f"1 + f x share = {t['floor_from_encoder_share']:.3f})")
            lines.append(f"  {'MET ' if t['met'] else 'MISS'} {t['target']:<37} {t['host']}/{t['encoder']} "
                         f"N={t['n_points']} {t['op']} {t.get('variant', '')}: {t['value']:.3f} "
                         f"[IQR {t['iqr'][0]:.3f}-{t['iqr'][1]:.3f}, n={t['n']}] (limit {t['limit']:.3f}){extra}")
    return lines
