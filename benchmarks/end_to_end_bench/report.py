"""The report: the issue's JSON keys assembled from the unit results, the goals, and the text tables."""

from __future__ import annotations

import math

from typing import Any, Dict, List, Optional

from .constants import GOALS, RECIPES


def latest_results(lines: List[Dict[str, Any]]) -> Dict[str, Dict[str, Any]]:
    """Unit id -> its result: the finished one, else the last progress line (marked ``partial``)."""
    done: Dict[str, Dict[str, Any]] = {}
    progress: Dict[str, Dict[str, Any]] = {}
    for line in lines:
        if line.get("skipped"):
            continue
        if line.get("progress"):
            progress[line["id"]] = {**line, "result": {**line["result"], "partial": True}}
        else:
            done[line["id"]] = line
    return {**{k: v for k, v in progress.items() if k not in done}, **done}


def same_decode(repeats: List[Dict[str, Dict[str, Any]]], t: int) -> Dict[str, Any]:
    """The paired ratio at ``t`` tokens with each repeat's decode time pooled over its two runs.

    Both variants decode the same tokens with the same LLM (the plugin runs once per scene, in the prefill:
    ``encoder_calls`` is 1 per generate), so their decode times differ only by the machine's noise -- which, for a
    memory-bound decode on a shared CPU, can exceed the plugin's prefill cost. Per repeat:
    ``(P_w + D) / (P_u + D)`` with ``P`` each run's prefill and ``D`` the mean of the two runs' decode times.
    Returns the spread of those ratios and the decode seconds per token of each variant.
    """
    from overhead_bench import spread

    k = str(int(t))
    ratios, per_tok_u, per_tok_w = [], [], []
    for r in repeats:
        u, w = r["unwrapped"], r["auto"]
        pu, pw = u["prefill_s"], w["prefill_s"]
        du, dw = u["tokens"][k]["time_s"] - pu, w["tokens"][k]["time_s"] - pw
        d = 0.5 * (du + dw)
        ratios.append((pw + d) / (pu + d))
        if int(t) > 1:
            per_tok_u.append(du / (int(t) - 1))
            per_tok_w.append(dw / (int(t) - 1))
    s = spread(ratios)
    return {"ratio": s["median"], "iqr": [s["q1"], s["q3"]], "n": s["n"],
            "decode_s_per_token": {"unwrapped": spread(per_tok_u)["median"], "wrapped": spread(per_tok_w)["median"]},
            "method": "each repeat's decode time pooled over its unwrapped and wrapped runs (the same decode work)"}


def extrapolate(repeats: List[Dict[str, Dict[str, Any]]], measured: int, target: int, f: float) -> Dict[str, Any]:
    """The ratio at ``target`` new tokens from runs of ``measured`` tokens: per run, prefill (time to the first token)
    + the run's own decode time per token x (target - 1); paired per repeat like the measured ratios.

    Exact where the wrapped and the unwrapped decode step cost the same (the plugin runs once per scene, in the
    prefill: one encoder call per generate) and the per-token cost does not grow over the extra tokens (it grows
    with the KV cache, so the extrapolated decode is slightly short and the ratio slightly high).
    """
    from overhead_bench import spread

    def total(s, key="time_s"):
        row = s["tokens"][str(measured)]
        t = row[key]
        pre = s["prefill_s"] * t / row["time_s"]  # the prefill on the time basis, scaled for the wall-clock one
        return pre + (t - pre) * (target - 1) / max(measured - 1, 1)

    ratios = [total(r["auto"]) / total(r["unwrapped"]) for r in repeats]
    shares = [r["unwrapped"]["encoder_s"] / total(r["unwrapped"]) for r in repeats]
    rs, fl = spread(ratios), spread([1 + f * e for e in shares])
    return {"ratio": _r(rs["median"]), "iqr": [_r(rs["q1"]), _r(rs["q3"])], "floor": _r(fl["median"]),
            "encoder_share": _r(spread(shares)["median"]), "n": rs["n"],
            "wall_s": _secs(spread([total(r["unwrapped"], "wall_s") for r in repeats])["median"]),
            "ratio_to_floor": None if rs["median"] is None else _r(rs["median"] / fl["median"]),
            "extrapolated_from_tokens": measured,
            "method": "prefill + measured decode time per token x (tokens - 1), per run; not measured"}


def _r(x: Optional[float], n: int = 4) -> Optional[float]:
    return None if x is None else round(float(x), n)


def _secs(x: Optional[float]) -> Optional[float]:
    """Seconds to 1 decimal, or to 3 significant digits where that needs more decimals (a fast tiny run's time
    must not round to 0)."""
    if x is None:
        return None
    x = float(x)
    if x == 0.0 or not math.isfinite(x):
        return x
    return round(x, max(1, 2 - int(math.floor(math.log10(abs(x))))))


def assemble(lines: List[Dict[str, Any]], primary: str = "sonata") -> Dict[str, Any]:
    """The issue's keys from the unit results: ``infer``, ``infer_peak_ratio``, ``train``, plus per-encoder
    inference, the ``infer`` command, and every unit's summary."""
    units = latest_results(lines)
    by_encoder: Dict[str, Dict[str, Any]] = {}
    cli: Dict[str, Any] = {}
    train: Dict[str, Any] = {}
    train_by_encoder: Dict[str, Dict[str, Any]] = {}
    train_by_points: Dict[str, Dict[str, Dict[str, Any]]] = {}  # encoder -> recipe -> points -> row
    def order(item):
        u = item[1]["unit"]
        return (u["kind"], u["encoder"], int(u.get("tokens", 0)), u.get("recipe", ""))

    for uid, line in sorted(units.items(), key=order):
        u, res = line["unit"], line["result"]
        s = res["summary"]
        # stopped by the deadline after its last planned repeat is complete, not partial
        partial = bool(res.get("partial") or (res.get("stopped") and s.get("n_repeats", 0) < u.get("repeats", 0)))
        if u["kind"] == "infer":
            enc = by_encoder.setdefault(u["encoder"], {"tokens": {}, "peak_ratio": None})
            for t, row in s["tokens"].items():
                if t not in enc["tokens"] or int(u["tokens"]) == int(t):  # a token count's own unit wins
                    enc["tokens"][t] = {"ratio": _r(row["ratio"]), "floor": _r(row["floor"]),
                                        "iqr": [_r(x) for x in row["iqr"]], "wall_s": _secs(row["wall_s"]),
                                        "wrapped_wall_s": _secs(row["wrapped_wall_s"]),
                                        "ratio_to_floor": _r(row["ratio_to_floor"]),
                                        "encoder_share": _r(row["encoder_share"]), "wall_ratio": _r(row["wall_ratio"]),
                                        "n": row["n"], "points": u["points"], "partial": partial,
                                        "from_unit": uid}
                    if res.get("repeats"):
                        pooled = same_decode(res["repeats"], int(t))
                        enc["tokens"][t]["same_decode"] = {
                            "ratio": _r(pooled["ratio"]), "iqr": [_r(x) for x in pooled["iqr"]], "n": pooled["n"],
                            "decode_s_per_token": {k: _r(v) for k, v in pooled["decode_s_per_token"].items()},
                            "method": pooled["method"]}
            if enc["peak_ratio"] is None:  # the shortest decode's unit (the units come sorted by token count)
                enc.update(peak_ratio=_r(s["peak_ratio"]), rss_peak_ratio=_r(s["rss_peak_ratio"]),
                           prefill_ratio=_r(s["prefill_ratio"]), unwrapped_peak_bytes=s["unwrapped_peak_bytes"],
                           encoder_calls_wrapped=s["encoder_calls_wrapped"],
                           encoder_calls_unwrapped=s["encoder_calls_unwrapped"],
                           foreground_fraction=_r(res.get("input", {}).get("foreground_fraction")))
        elif u["kind"] == "cli":
            cli[u["encoder"]] = {k: (_r(v) if isinstance(v, float) else v) for k, v in s.items()}
            cli[u["encoder"]]["partial"] = partial
        else:
            auto = s["variants"].get("auto", {})
            row = {"step_ratio": _r(auto.get("step_ratio")), "step_floor": _r(s["floor"]),
                   "peak_ratio": _r(auto.get("peak_ratio")), "trainable": auto.get("trainable"),
                   "iqr": [_r(x) for x in auto.get("iqr", [None, None])],
                   "ratio_to_floor": _r(auto.get("ratio_to_floor")), "encoder_share": _r(s["encoder_share"]),
                   "wall_ratio": _r(auto.get("wall_ratio")), "unwrapped_step_s": _secs(s["unwrapped_step_s"]),
                   "unwrapped_step_wall_s": _secs(s["unwrapped_step_wall_s"]),
                   "unwrapped_peak_bytes": s["unwrapped_peak_bytes"], "host_trainable": s["host_trainable"],
                   "optimizer": auto.get("optimizer"), "optimizer_groups": auto.get("optimizer_groups"),
                   "n": auto.get("n"), "points": u["points"], "partial": partial,
                   "encoder_backward_s": _r(auto.get("encoder_backward_s"), 2),
                   "variants": {v: {"step_ratio": _r(x["step_ratio"]), "iqr": [_r(y) for y in x["iqr"]],
                                    "ratio_to_floor": _r(x["ratio_to_floor"]), "peak_ratio": _r(x["peak_ratio"]),
                                    "trainable": x["trainable"], "n": x["n"],
                                    "encoder_backward_s": _r(x["encoder_backward_s"], 2)}
                                for v, x in s["variants"].items() if v != "auto"}}
            train_by_points.setdefault(u["encoder"], {}).setdefault(u["recipe"], {})[str(u["points"])] = row
    extrapolated: Dict[str, Dict[str, Any]] = {}
    for uid, line in units.items():  # 1500 new tokens where only shorter answers were measured
        u, res = line["unit"], line["result"]
        if u["kind"] != "infer" or not res.get("repeats") or "1500" in by_encoder.get(u["encoder"], {}).get("tokens", {}):
            continue
        if int(u["tokens"]) < 1500 and int(u["tokens"]) >= max(int(k) for k in by_encoder[u["encoder"]]["tokens"]):
            f = res.get("input", {}).get("foreground_fraction")
            if f is not None:
                extrapolated.setdefault(u["encoder"], {})["1500"] = extrapolate(res["repeats"], int(u["tokens"]), 1500, f)
    primary_enc = primary if primary in by_encoder else next(iter(by_encoder), None)
    for enc, recipes in train_by_points.items():  # the headline row of a recipe: its smallest measured size
        train_by_encoder[enc] = {r: by_n[min(by_n, key=int)] for r, by_n in recipes.items()}
    train = train_by_encoder.get(primary, next(iter(train_by_encoder.values()), {}))
    train = {r: train[r] for r in RECIPES if r in train}
    return {
        "infer": by_encoder.get(primary_enc, {}).get("tokens", {}) if primary_enc else {},
        "infer_peak_ratio": by_encoder.get(primary_enc, {}).get("peak_ratio") if primary_enc else None,
        "infer_encoder": primary_enc,
        "infer_by_encoder": by_encoder,
        "infer_extrapolated": extrapolated,
        "infer_command": cli,
        "train": train,
        "train_by_encoder": train_by_encoder,
        "train_by_points": train_by_points,
        "unit_summaries": {uid: {"unit": line["unit"], "summary": line["result"]["summary"],
                                 "partial": bool(line["result"].get("partial") or (line["result"].get("stopped") and
                                                 line["result"]["summary"].get("n_repeats", 0) < line["unit"].get("repeats", 0))),
                                 "seconds": line["result"].get("seconds"),
                                 "load_average_at_end": line["result"].get("load_average_at_end")}
                           for uid, line in sorted(units.items())},
    }


def train_rows(report: Dict[str, Any]):
    """``(encoder, recipe, row, size label)`` of every measured training unit (every point count of a recipe; the
    label names the count where a recipe has several, e.g. ``" at 50k points"``)."""
    by_points = report.get("train_by_points") or {e: {r: {str(row["points"]): row} for r, row in rs.items()}
                                                  for e, rs in report["train_by_encoder"].items()}
    for enc, recipes in by_points.items():
        for recipe, by_n in recipes.items():
            for n in sorted(by_n, key=int):
                yield enc, recipe, by_n[n], (f" at {int(n) // 1000}k points" if len(by_n) > 1 else "")


def evaluate_goals(report: Dict[str, Any], device: str) -> List[Dict[str, Any]]:
    """The issue's item 3: CPU ratios within 5 % of their floor, peak <= 1.10; GPU absolute limits."""
    out = []
    cuda = device.startswith("cuda")
    g = GOALS["cuda" if cuda else "cpu"]

    def add(what, value, limit, **extra):
        if value is None:
            return
        out.append({"goal": what, "value": value, "limit": round(limit, 4), "met": bool(value <= limit), **extra})

    for enc, e in report["infer_by_encoder"].items():
        for t, row in e["tokens"].items():
            if cuda:
                if t == "600":
                    add(f"infer {enc} {t} tokens <= {g['infer_600']}", row["ratio"], g["infer_600"])
            elif row["floor"] is not None:
                add(f"infer {enc} {t} tokens within 5% of floor", row["ratio"], g["infer_within_floor"] * row["floor"],
                    floor=row["floor"])
                pooled = row.get("same_decode") or {}
                add(f"infer {enc} {t} tokens, decode pooled, within 5% of floor", pooled.get("ratio"),
                    g["infer_within_floor"] * row["floor"], floor=row["floor"])
        add(f"infer {enc} peak <= {g['peak']}", e.get("peak_ratio"), g["peak"])
    for enc, recipe, row, sized in train_rows(report):
        rows = [("auto", row["step_ratio"], row["peak_ratio"])] + [
            (v, x["step_ratio"], x["peak_ratio"]) for v, x in row["variants"].items()]
        for v, step, peak in rows:
            name = f"train {enc} {recipe}" + ("" if v == "auto" else f" [{v}]") + sized
            if cuda:
                add(f"{name} step <= {g['step']}", step, g["step"])
            else:
                add(f"{name} step within 5% of floor", step, g["step_within_floor"] * row["step_floor"],
                    floor=row["step_floor"])
            add(f"{name} peak <= {g['peak']}", peak, g["peak"])
    return out


def _f(x: Optional[float], fmt: str = "{:.3f}") -> str:
    return "n/a" if x is None else fmt.format(x)


def _iqr(iqr) -> str:
    if not iqr or iqr[0] is None:
        return ""
    return f" [{iqr[0]:.3f}-{iqr[1]:.3f}]"


VARIANT_NAMES = {"nograd": "`prototype_grad=\"never\"`", "codefrozen": "`train_code_stem=False`",
                 "protograd": "`prototype_grad=\"auto\"` (the filtered passes with autograd while the encoder trains)",
                 "codetrained": "`train_code_stem=True` (the code columns trained through the frozen encoder)"}


def table_lines(report: Dict[str, Any]) -> List[str]:
    """The user-facing table (markdown): per-scene latency, step time and memory per recipe, each beside its floor."""
    lines = ["| what (median wrapped / unwrapped, paired repeats [IQR]) | ratio | floor 1 + f*e | unwrapped | peak memory |",
             "|---|---|---|---|---|"]
    for enc, e in report["infer_by_encoder"].items():
        for t in sorted(e["tokens"], key=int):
            row = e["tokens"][t]
            lines.append(f"| one scene, {row['points'] // 1000}k points, prefill + {t} new tokens, {enc} | "
                         f"{_f(row['ratio'])}{_iqr(row['iqr'])} (n={row['n']}{', partial' if row['partial'] else ''}) | "
                         f"{_f(row['floor'])} (e={_f(row['encoder_share'], '{:.2f}')}) | {_f(row['wall_s'], '{:.0f}')} s wall | "
                         f"{_f(e.get('peak_ratio'))} |")
            pooled = row.get("same_decode")
            if pooled:
                dec = pooled["decode_s_per_token"]
                lines.append(f"| ... the same runs, each repeat's decode time pooled over its two runs (the same decode "
                             f"work; decode {_f(dec['unwrapped'], '{:.3f}')} / {_f(dec['wrapped'], '{:.3f}')} s per token "
                             f"unwrapped / wrapped) | {_f(pooled['ratio'])}{_iqr(pooled['iqr'])} | {_f(row['floor'])} | | |")
    for enc, by_t in report.get("infer_extrapolated", {}).items():
        for t, row in by_t.items():
            lines.append(f"| ... {t} new tokens, {enc}: *extrapolated* from the {row['extrapolated_from_tokens']}-token runs "
                         f"(their prefill + their decode time per token) | {_f(row['ratio'])}{_iqr(row['iqr'])} | "
                         f"{_f(row['floor'])} (e={_f(row['encoder_share'], '{:.2f}')}) | ~{_f(row['wall_s'], '{:.0f}')} s wall | |")
    for enc, c in report["infer_command"].items():
        lines.append(f"| `spatiallm-rgbb infer`, {enc}, per scene ({c['tokens']} new tokens; model load apart: "
                     f"{_f(c['model_load_wall_s'], '{:.0f}')} s unwrapped, {_f(c['wrapped_model_load_wall_s'], '{:.0f}')} s "
                     f"wrapped) | {_f(c['ratio'])}{_iqr(c['iqr'])} (n={c['n']}) | | "
                     f"{_f(c['per_scene_wall_s'], '{:.0f}')} s wall | |")
    for enc, recipe, row, _ in train_rows(report):
        tr = row["trainable"] or {}
        lines.append(f"| Trainer step, `{recipe}`, {enc}, {row['points'] // 1000}k points (plugin params trained: "
                     f"{tr.get('plugin_trainable', 'n/a'):,}) | {_f(row['step_ratio'])}{_iqr(row['iqr'])} "
                     f"(n={row['n']}{', partial' if row['partial'] else ''}) | {_f(row['step_floor'])} "
                     f"(e={_f(row['encoder_share'], '{:.2f}')}) | {_f(row['unwrapped_step_s'], '{:.0f}')} s | "
                     f"{_f(row['peak_ratio'])} |")
        for v, x in row["variants"].items():
            lines.append(f"| ... with {VARIANT_NAMES.get(v, v)} (plugin params trained: "
                         f"{(x['trainable'] or {}).get('plugin_trainable', 'n/a'):,}) | {_f(x['step_ratio'])}"
                         f"{_iqr(x['iqr'])} | {_f(row['step_floor'])} | | {_f(x['peak_ratio'])} |")
    return lines


def summary_lines(report: Dict[str, Any]) -> List[str]:
    m = report["machine"]
    lines = [report.get("command", ""), report.get("note", ""),
             f"device {report['device']}; machine {m.get('cpu_model')}, {m.get('logical_cores')} cores, torch "
             f"{m.get('torch')}, {m.get('torch_threads')} thread(s); time basis {report['time_basis']}"]
    for run in report.get("runs", []):
        start = (run.get("machine") or {}).get("load_average_at_start")
        end = run.get("load_average_at_end") or (run.get("machine") or {}).get("load_average_at_end")
        lines.append(f"run {run.get('started')}: {run.get('command')} (load average {start} -> {end}"
                     + (f", {run['elapsed_s'] / 60:.0f} min" if run.get("elapsed_s") else "") + ")")
    lines.append("")
    lines += table_lines(report)
    lines += ["", f"goals ({sum(g['met'] for g in report['goals'])}/{len(report['goals'])} met):"]
    for g in report["goals"]:
        lines.append(f"  {'MET ' if g['met'] else 'MISS'} {g['goal']}: {g['value']:.3f} (limit {g['limit']:.3f})")
    return lines
