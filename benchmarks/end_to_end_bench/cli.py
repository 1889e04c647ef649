"""``spatiallm-rgbb infer`` on a folder of scenes: the per-scene time a user sees, the model load apart.

The host is saved once (``save_pretrained`` + tokenizer), a ``save_adapter`` folder beside it, and a folder of
synthetic scenes as PLY files with per-point group labels (``--labels <folder> --label_map groups``). The command
runs in this process through :func:`spatiallm_rgbb.infer.command.run` -- the real command, flags parsed by its own
parser -- once unwrapped (no ``--adapter``) and once wrapped, interleaved (ABBA) over repeats. Two functions are
wrapped for the measurement only: ``loading.load_model`` (its time is the model load, reported apart; the loaded
model's ``generate`` gets ``min_new_tokens = max_new_tokens``, so every scene decodes the same forced count) and
``command.run_scene`` (one scene: PLY read, cleanup, preprocessing, generate, layout decode, atomic write).
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Sequence

import numpy as np
import torch

from overhead_bench import spread

from .clock import Clock


def write_scenes(folder: Path, n_points: int, seeds: Sequence[int]) -> Dict[str, Any]:
    """PLY + ``labels/<stem>.npy`` (group ids) of synthetic scenes dense enough for about ``n_points`` voxels."""
    from spatiallm_rgbb.synth import SceneConfig, generate_scene, write_ply

    (folder / "scenes").mkdir(parents=True, exist_ok=True)
    (folder / "labels").mkdir(exist_ok=True)
    ppm = max(20.0, 300.0 * n_points / 50_000 * 1.2)  # as overhead_bench.inputs.make_input's first try
    info = []
    for s in seeds:
        scene = generate_scene(int(s), SceneConfig().replace(points_per_m2=ppm))
        stem = f"scene_{int(s):03d}"
        write_ply(folder / "scenes" / f"{stem}.ply", scene.points, scene.colors)
        np.save(folder / "labels" / f"{stem}.npy", scene.groups.astype(np.int64))
        info.append({"scene": stem, "points": int(scene.points.shape[0]),
                     "foreground_fraction_of_points": float((scene.groups > 0).mean())})
    return {"points_per_m2": ppm, "scenes": info}


def save_model(model, tokenizer, folder: Path) -> Dict[str, str]:
    """The host (unwrapped) as a ``save_pretrained`` folder and its defaults adapter as a ``save_adapter`` one."""
    import spatiallm_rgbb as rgbb

    if rgbb.is_wrapped(model):
        rgbb.unwrap(model)
    model.save_pretrained(str(folder / "model"))
    tokenizer.save_pretrained(str(folder / "model"))
    torch.manual_seed(0)
    rgbb.wrap(model)
    rgbb.save_adapter(model, folder / "adapter")
    rgbb.unwrap(model)
    return {"model": str(folder / "model"), "adapter": str(folder / "adapter")}


def run_cli_once(argv: List[str], clock: Clock, forced_tokens: int) -> Dict[str, Any]:
    """One ``spatiallm-rgbb infer`` invocation; the model load and every scene timed."""
    from spatiallm_rgbb.infer import command, loading

    record: Dict[str, Any] = {"scenes": {}}
    orig_load, orig_scene = loading.load_model, command.run_scene

    def timed_load(*a, **k):
        clock.sync()
        m0 = clock.mark()
        model, tok = orig_load(*a, **k)
        clock.sync()
        record["load"] = clock.seconds(m0, clock.mark())
        gen = model.generate

        @functools.wraps(gen)
        def forced(*ga, **gk):
            gk["min_new_tokens"] = gk.get("max_new_tokens")
            return gen(*ga, **gk)

        model.generate = forced
        return model, tok

    def timed_scene(job, *a, **k):
        clock.sync()
        m0 = clock.mark()
        line = orig_scene(job, *a, **k)
        clock.sync()
        record["scenes"][Path(job.cloud).stem] = clock.seconds(m0, clock.mark())
        return line

    parser = command.add_arguments(argparse.ArgumentParser(prog=command.PROG))
    args = parser.parse_args(argv)
    loading.load_model, command.run_scene = timed_load, timed_scene
    try:
        rc = command.run(args)
    finally:
        loading.load_model, command.run_scene = orig_load, orig_scene
    if rc != 0:
        raise RuntimeError(f"spatiallm-rgbb infer {' '.join(argv)} exited {rc}")
    record["rc"] = rc
    return record


def run_cli(model, tokenizer, n_points: int, seeds: Sequence[int], tokens: int, repeats: int, clock: Clock,
            device: torch.device, log: Callable[[str], None] = print, label: str = "", on_repeat=None) -> Dict[str, Any]:
    """Interleaved unwrapped / wrapped ``infer`` runs on one folder of scenes; per-scene paired ratios."""
    with tempfile.TemporaryDirectory(prefix="rgbb_e2e_cli_") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        scenes = write_scenes(root, n_points, seeds)
        paths = save_model(model, tokenizer, root)
        template = root / "code_template.txt"  # empty: the prompt of the model-level runs (build_prompt's default)
        template.write_text("")
        log(f"{label} model saved and {len(seeds)} scenes written in {time.perf_counter() - t0:.0f} s")
        dtype = "bfloat16" if device.type == "cuda" else "float32"
        common = ["-p", str(root / "scenes"), "-m", paths["model"], "--greedy", "--max_new_tokens", str(tokens),
                  "--device", device.type, "--inference_dtype", dtype, "-t", str(template)]
        argv = {"unwrapped": common + ["-o", str(root / "out_unwrapped")],
                "wrapped": common + ["-o", str(root / "out_wrapped"), "--adapter", paths["adapter"],
                                     "--labels", str(root / "labels"), "--label_map", "groups"]}
        kept = []
        for r in range(repeats):
            order = ["unwrapped", "wrapped"] if r % 2 == 0 else ["wrapped", "unwrapped"]
            rep = {}
            for v in order:
                rep[v] = run_cli_once(argv[v], clock, tokens)
                log(f"{label} repeat {r} {v}: load {rep[v]['load']['time']:.1f} s; per scene "
                    + ", ".join(f"{s['time']:.1f} s" for s in rep[v]["scenes"].values()))
            kept.append(rep)
            if on_repeat is not None:
                on_repeat(_result(kept, tokens, scenes))
    return _result(kept, tokens, scenes)


def _result(kept, tokens, scenes) -> Dict[str, Any]:
    ratios, wall_ratios, per_scene, per_scene_w, loads, loads_w = [], [], [], [], [], []
    for rep in kept:
        for stem, u in rep["unwrapped"]["scenes"].items():
            w = rep["wrapped"]["scenes"][stem]
            ratios.append(w["time"] / u["time"])
            wall_ratios.append(w["wall"] / u["wall"])
            per_scene.append(u["wall"])
            per_scene_w.append(w["wall"])
        loads.append(rep["unwrapped"]["load"]["wall"])
        loads_w.append(rep["wrapped"]["load"]["wall"])
    s, sw = spread(ratios), spread(wall_ratios)
    summary = {"tokens": int(tokens), "ratio": s["median"], "iqr": [s["q1"], s["q3"]], "n": s["n"],
               "wall_ratio": sw["median"], "wall_iqr": [sw["q1"], sw["q3"]],
               "per_scene_wall_s": spread(per_scene)["median"], "wrapped_per_scene_wall_s": spread(per_scene_w)["median"],
               "model_load_wall_s": spread(loads)["median"], "wrapped_model_load_wall_s": spread(loads_w)["median"],
               "scenes": scenes, "n_repeats": len(kept)}
    return {"summary": summary, "repeats": list(kept)}
