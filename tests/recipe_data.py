"""A tiny dataset in SpatialLM's fine-tuning layout, for the ``spatiallm-rgbb train`` tests.

``root/pcd/<id>.ply`` + ``root/layout/<id>.txt`` + ``root/labels/<id>.npy`` from the project's synthetic
generator, ``root/split.csv`` with SpatialLM's columns ``id,split``, and the ShareGPT records + ``dataset_info.json``
either written by SpatialLM's own ``python -m spatiallm.tuner.create_dataset`` (:func:`run_create_dataset`, when its
source is given) or, for the tests that need no SpatialLM, in the same documented format by :func:`write_records`.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import List, Optional

CODE_TEMPLATE = "@dataclass\nclass Wall:\n    a: int\n"


def write_scenes(root: Path, n: int = 3, seed: int = 5) -> List[str]:
    """Synthetic scenes as pcd/, layout/, labels/ and an ``id,split`` split.csv (all train); returns the ids."""
    from spatiallm_rgbb.synth import SceneConfig, write_dataset

    rows = write_dataset(root, n, seed, SceneConfig.tiny(), overwrite=True)
    ids = [r["id"] for r in rows]
    with open(root / "split.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "split"])
        for sid in ids:
            w.writerow([sid, "train"])
    (root / "code_template.txt").write_text(CODE_TEMPLATE)
    return ids


def write_records(root: Path, ids: List[str], name: str = "tiny") -> None:
    """The records and ``dataset_info.json`` create_dataset writes (its format: human ``<point_cloud>`` turn, gpt
    ``<|layout_s|>{layout}<|layout_e|>``, ``point_clouds: ["pcd/<id>.ply"]``); the layout text as in the file."""
    records = []
    for sid in ids:
        layout = (root / "layout" / f"{sid}.txt").read_text()
        records.append({"conversations": [
            {"from": "human", "value": f"<point_cloud>Detect boxes. The reference code is as followed: {CODE_TEMPLATE}"},
            {"from": "gpt", "value": f"<|layout_s|>{layout}<|layout_e|>"}],
            "point_clouds": [f"pcd/{sid}.ply"]})
    (root / f"{name}_train.json").write_text(json.dumps(records, indent=2))
    (root / f"{name}_val.json").write_text("[]")
    entry = lambda split: {"file_name": f"{name}_{split}.json", "formatting": "sharegpt",  # noqa: E731
                           "columns": {"messages": "conversations", "point_clouds": "point_clouds"}}
    (root / "dataset_info.json").write_text(json.dumps({f"{name}_train": entry("train"), f"{name}_val": entry("val")}))


def run_create_dataset(root: Path, src: str, name: str = "tiny", python: Optional[str] = None) -> None:
    """SpatialLM's own ``python -m spatiallm.tuner.create_dataset -d root -s split.csv --code_template_file F -n name``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([src] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    subprocess.run([python or sys.executable, "-m", "spatiallm.tuner.create_dataset", "-d", str(root), "-s",
                    str(root / "split.csv"), "--code_template_file", str(root / "code_template.txt"), "-n", name],
                   check=True, env=env, capture_output=True, text=True)
