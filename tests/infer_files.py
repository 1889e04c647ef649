"""Saved folders the infer tests run on (importable: pytest puts tests/ on sys.path).

:func:`make_infer_files` writes, under ``root``: ``model/`` (a tiny reference host + tokenizer,
``save_pretrained``), ``standin/`` (the same weights under the ``model_type`` of :mod:`standin_host`, written
without importing that module), ``adapter/`` (a ``save_adapter`` folder), ``scenes/{scene,other}.ply`` (the tiny
room, open3d), ``labels/scene.npy`` (its oracle groups), ``layout.txt`` (its layout).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Dict

import numpy as np
import torch

STANDIN_TYPE = "rgbb_test_standin"  # standin_host.MODEL_TYPE, repeated so that this module does not import it


def make_infer_files(root: Path) -> Dict[str, Any]:
    import spatiallm_rgbb as rgbb
    from spatiallm_rgbb.data.oracle import oracle_from_text
    from spatiallm_rgbb.data.ply import write_point_cloud
    from spatiallm_rgbb.data.tiny_scene import tiny_room

    from ddp_worker import build_host, tokenizer

    root = Path(root)
    build_host(wrap=False).save_pretrained(str(root / "model"))
    tokenizer().save_pretrained(str(root / "model"))
    shutil.copytree(root / "model", root / "standin")
    cfg_path = root / "standin" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg.update(model_type=STANDIN_TYPE, architectures=["StandinForCausalLM"])
    cfg_path.write_text(json.dumps(cfg))
    adapted = build_host()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in rgbb.get_plugin(adapted).parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)
    rgbb.save_adapter(adapted, root / "adapter")
    room = tiny_room(step=0.25)
    (root / "scenes").mkdir()
    for name, shift in (("scene", 0.0), ("other", 0.3)):
        write_point_cloud(str(root / "scenes" / f"{name}.ply"), room.points + shift, colors=room.colors)
    groups = oracle_from_text(room.points, room.layout_text).groups
    (root / "labels").mkdir()
    np.save(root / "labels" / "scene.npy", groups)
    (root / "layout.txt").write_text(room.layout_text)
    return {"root": root, "points": room.points, "colors": room.colors, "groups": groups}


def fake_hub_cache(cache: Path, repo_id: str, folder: Path, commit: str = "0" * 39 + "1") -> Path:
    """Lay ``folder``'s files out as huggingface_hub's cache holds a downloaded model repo ``repo_id``.

    ``cache/models--org--name/{refs/main, snapshots/<commit>/...}``; returns the snapshot folder.
    """
    repo = Path(cache) / ("models--" + repo_id.replace("/", "--"))
    snapshot = repo / "snapshots" / commit
    shutil.copytree(folder, snapshot)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    return snapshot


def infer_args(model_path, *extra: str) -> list:
    """``-m model_path`` and the common fast flags: greedy, 12 new tokens, CPU, float32."""
    return ["-m", str(model_path), "--greedy", "--max_new_tokens", "12", "--device", "cpu",
            "--inference_dtype", "float32", *extra]
