"""Checks 11-13: ``spatiallm-rgbb infer`` on a tiny REAL SpatialLM checkpoint folder, as a user runs it.

The folder is ``save_pretrained`` of SpatialLM's own ``SpatialLMQwenForCausalLM`` (tiny, random weights) plus the
project's offline layout tokenizer (``spatiallm_rgbb.models.tokenizer``, SpatialLM's point tokens and ChatML
template) saved as a Hugging Face tokenizer. ``infer`` runs as a subprocess (the installed console script), so the
model type ``spatiallm_qwen`` must be registered by infer's own loader importing ``spatiallm``.

- 11: a black scene (no semantic source): without ``--compat`` the build fails where flash_attn is missing;
  with ``--compat`` it writes the layout, logs one line per applied fix, every input voxel is "other", and the
  written layout equals an in-process ``predict_layout`` of the same folder.
- 12: ``--adapter`` (save_adapter of a randomised plugin on the loaded host) + ``--layout`` oracle, single file:
  the oracle colours furniture, wall and opening voxels.
- 13: a folder of two clouds with a folder of per-cloud oracle layouts and an output folder.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

from .context import Ctx, expect
from .env import build_host, make_scene

COUNTS = re.compile(r"input voxels: furniture (\d+), wall (\d+), opening (\d+), other (\d+)")
COMPAT_LINE = re.compile(r"compat fix (\w+):")


def oracle_text() -> str:
    """The metric layout of :func:`make_scene`'s box room (its frame: the room's min corner is the origin)."""
    W, D, H = 4.0, 3.5, 2.6
    return "\n".join([
        f"wall_0=Wall(0,0,0,{W},0,0,{H},0.0)",
        f"wall_1=Wall({W},0,0,{W},{D},0,{H},0.0)",
        f"wall_2=Wall({W},{D},0,0,{D},0,{H},0.0)",
        f"wall_3=Wall(0,{D},0,0,0,0,{H},0.0)",
        "door_0=Door(wall_0,1.45,0.0,1.0,0.9,2.0)",
        f"window_0=Window(wall_1,{W},1.6,1.35,1.2,0.9)",
        "bbox_0=Bbox(cabinet,2.9,2.5,0.375,0.0,1.0,1.0,0.75)",
    ]) + "\n"


def write_scene_ply(path: Path, seed: int, points: int, num_bins: int) -> Dict[str, int]:
    """A box-room cloud as PLY (metres, 0..255 colours); returns its group counts by make_scene's labels."""
    from spatiallm_rgbb.data.ply import write_point_cloud

    rows, groups = make_scene(np.random.default_rng(seed), points, num_bins)
    colors = np.clip(np.round((rows[:, 6:9] + 1.0) * 127.5), 0, 255).astype(np.uint8)
    write_point_cloud(str(path), rows[:, 3:6].astype(np.float64), colors=colors)
    return {n: int((groups == g).sum()) for g, n in enumerate(("other", "furniture", "wall", "opening"))}


class InferSetup:
    """The checkpoint folder, the scenes and the command line shared by checks 11-13 (built on first use)."""

    def __init__(self, c: Ctx):
        from spatiallm_rgbb.models.tokenizer import build_layout_tokenizer, point_token_ids

        self.c = c
        self._tmp = None
        if c.args.work_dir:
            self.root = Path(c.args.work_dir).resolve()
            self.root.mkdir(parents=True, exist_ok=True)
        else:
            self._tmp = tempfile.TemporaryDirectory(prefix="real_spatiallm_infer_")
            self.root = Path(self._tmp.name)
        tok = build_layout_tokenizer()
        ids = point_token_ids(tok)
        host = build_host(c.spl, c.pc, torch.device("cpu"), c.seed + 3, projector=c.args.projector,
                          vocab=len(tok), token_ids=ids)
        host.config.eos_token_id = tok.eos_token_id
        self.model_dir = self.root / "tiny_spatiallm_qwen"
        host.save_pretrained(str(self.model_dir))
        tok.save_pretrained(str(self.model_dir))
        (self.root / "code_template.txt").write_text("")  # SpatialLM's -t default file, in the working dir
        self.scenes = self.root / "scenes"
        self.layouts = self.root / "layouts"
        self.scenes.mkdir(exist_ok=True)
        self.layouts.mkdir(exist_ok=True)
        self.truth: Dict[str, Dict[str, int]] = {}
        for i, name in enumerate(("room_a", "room_b")):
            self.truth[name] = write_scene_ply(self.scenes / f"{name}.ply", c.seed + 10 + i, c.args.points,
                                               c.pc["num_bins"])
            (self.layouts / f"{name}.txt").write_text(oracle_text())
        self.adapter_dir: Optional[Path] = None

    def command(self) -> List[str]:
        script = Path(sys.executable).with_name("spatiallm-rgbb")
        return [str(script)] if script.is_file() else [sys.executable, "-m", "spatiallm_rgbb"]

    def run(self, *args: str, compat: bool = True) -> Tuple[int, str, float]:
        """``infer -m <folder> ... --device cpu --greedy`` in the work dir; (exit code, stderr, seconds)."""
        argv = self.command() + ["infer", "-m", str(self.model_dir), "--device", "cpu", "--greedy", "--seed", "0",
                                 "--max_new_tokens", str(self.c.args.infer_tokens), *args]
        if compat:
            argv.append("--compat")
        env = dict(os.environ)
        if self.c.args.spatiallm_src:
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [os.path.abspath(self.c.args.spatiallm_src),
                                                              env.get("PYTHONPATH", "")]))
        env["OMP_NUM_THREADS"] = str(max(1, self.c.args.threads))
        t = time.time()
        proc = subprocess.run(argv, cwd=str(self.root), env=env, capture_output=True, text=True, timeout=900)
        return proc.returncode, proc.stderr, time.time() - t

    def make_adapter(self) -> Path:
        """save_adapter of a randomised plugin on the host loaded from the folder (as a trained adapter would be)."""
        if self.adapter_dir is None:
            from transformers import AutoModelForCausalLM

            host = AutoModelForCausalLM.from_pretrained(str(self.model_dir))
            self.c.rgbb.wrap(host)
            g = torch.Generator().manual_seed(77)
            with torch.no_grad():
                for p in self.c.rgbb.get_plugin(host).parameters():
                    p.copy_(torch.randn(p.shape, generator=g) * 0.3)
            self.adapter_dir = self.root / "rgbb_adapter"
            self.c.rgbb.save_adapter(host, str(self.adapter_dir))
        return self.adapter_dir

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()


def _setup(c: Ctx) -> InferSetup:
    if not hasattr(c, "infer_setup"):
        c.infer_setup = InferSetup(c)
    return c.infer_setup


def _counts(stderr: str) -> List[Dict[str, int]]:
    return [dict(zip(("furniture", "wall", "opening", "other"), map(int, m))) for m in COUNTS.findall(stderr)]


def _ok(rc: int, stderr: str, what: str) -> None:
    expect(rc == 0 and "Traceback" not in stderr, f"{what}: exit {rc}; stderr tail: {stderr.strip()[-600:]}")


def _compat_lines(stderr: str) -> List[str]:
    return COMPAT_LINE.findall(stderr)


def check_11_infer_black(c: Ctx) -> str:
    from spatiallm_rgbb import compat

    s = _setup(c)
    nums: Dict[str, Any] = {"model_dir_files": sorted(os.listdir(s.model_dir))}
    out = s.root / "out_black.txt"
    flash_missing = compat.needed("cpu").get("sonata_no_flash") is not None
    if flash_missing:
        rc0, err0, _ = s.run("-p", str(s.scenes / "room_a.ply"), "-o", str(s.root / "out_nocompat.txt"),
                             compat=False)
        nums["without_compat"] = {"exit": rc0, "last_line": err0.strip().splitlines()[-1] if err0.strip() else ""}
        expect(rc0 != 0 and "flash_attn" in err0, f"without --compat expected the flash_attn failure, got exit {rc0}")
    rc, err, dt = s.run("-p", str(s.scenes / "room_a.ply"), "-o", str(out))
    _ok(rc, err, "infer --compat (black)")
    lines = _compat_lines(err)
    expected = [n for n, why in compat.needed("cpu").items() if why is not None]
    counts = _counts(err)
    nums.update({"exit": rc, "seconds": round(dt, 2), "compat_lines": lines, "counts": counts,
                 "layout_bytes": out.stat().st_size if out.is_file() else None})
    expect(out.is_file(), f"{out} was not written")
    expect(sorted(lines) == sorted(expected), f"compat lines {lines}, expected one per needed fix {expected}")
    expect(len(counts) == 1 and counts[0]["furniture"] == counts[0]["wall"] == counts[0]["opening"] == 0,
           f"a black scene must leave every voxel 'other', got {counts}")
    # the written layout equals an in-process predict_layout of the same folder (same greedy settings)
    from spatiallm_rgbb.data.ply import read_point_cloud
    from spatiallm_rgbb.infer import load_model, predict_layout

    model, tok = load_model(str(s.model_dir), device="cpu")
    cloud = read_point_cloud(str(s.scenes / "room_a.ply"))
    res = predict_layout(model, tok, cloud.points, cloud.colors, None, seed=0, do_sample=False,
                         max_new_tokens=c.args.infer_tokens)
    nums["raw_tokens_in_process"] = len(tok(res.raw_text, add_special_tokens=False)["input_ids"])
    nums["layout_equal_in_process"] = res.text == out.read_text()
    c.numbers["check11"] = nums
    expect(nums["layout_equal_in_process"], "the CLI's layout differs from the in-process predict_layout")
    return (f"exit 0 in {dt:.1f}s; {len(lines)} compat lines ({', '.join(lines)}); voxels {counts[0]}; layout "
            f"== in-process ({nums['raw_tokens_in_process']} raw tokens)"
            + (f"; without --compat: exit {nums['without_compat']['exit']} (flash_attn)" if flash_missing else ""))


def check_12_infer_adapter_oracle(c: Ctx) -> str:
    s = _setup(c)
    adapter = s.make_adapter()
    out = s.root / "out_oracle.txt"
    rc, err, dt = s.run("-p", str(s.scenes / "room_a.ply"), "-o", str(out), "--adapter", str(adapter),
                        "--layout", str(s.layouts / "room_a.txt"))
    _ok(rc, err, "infer --compat --adapter --layout")
    counts = _counts(err)
    c.numbers["check12"] = {"exit": rc, "seconds": round(dt, 2), "counts": counts, "truth_points": s.truth["room_a"],
                            "compat_lines": _compat_lines(err)}
    expect(out.is_file(), f"{out} was not written")
    expect(len(counts) == 1 and all(counts[0][k] > 0 for k in ("furniture", "wall", "opening")),
           f"the oracle left a group uncoloured: {counts}")
    return f"exit 0 in {dt:.1f}s; oracle voxels {counts[0]} (scene points by label {s.truth['room_a']})"


def check_13_infer_folder(c: Ctx) -> str:
    s = _setup(c)
    adapter = s.make_adapter()
    out_dir = s.root / "out_folder"
    rc, err, dt = s.run("-p", str(s.scenes), "-o", str(out_dir), "--adapter", str(adapter),
                        "--layout", str(s.layouts))
    _ok(rc, err, "infer --compat on a folder")
    written = sorted(p.name for p in out_dir.glob("*.txt")) if out_dir.is_dir() else []
    counts = _counts(err)
    c.numbers["check13"] = {"exit": rc, "seconds": round(dt, 2), "written": written, "counts": counts}
    expect(written == ["room_a.txt", "room_b.txt"], f"output folder holds {written}")
    expect(len(counts) == 2 and all(x["wall"] > 0 and x["furniture"] > 0 for x in counts), f"counts {counts}")
    return f"exit 0 in {dt:.1f}s; wrote {written}; oracle voxels {counts}"
