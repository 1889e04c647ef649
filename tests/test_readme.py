"""The README's Python flow runs as written: every ```python block right after a ``<!-- runs as written`` marker is
executed, in README order, in one namespace, in a fresh working folder (the blocks write ``out/``)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
MARKED_BLOCK = re.compile(r"<!-- runs as written[^>]*-->\s*\n```python\n(.*?)\n```", re.S)


def marked_blocks(text: str) -> list:
    return MARKED_BLOCK.findall(text)


def test_the_readme_marks_its_python_flow():
    blocks = marked_blocks(README.read_text(encoding="utf-8"))
    assert len(blocks) >= 2, "the README's 'Try it in Python' and Trainer blocks carry the marker"
    assert "build_reference_host" in blocks[0] and "load_model" in blocks[0]  # says where model / tokenizer come from


@pytest.mark.slow  # the tiny host: a forward, a save/reload and two Trainer steps (~30 s on one CPU thread)
def test_the_readme_python_flow_runs_as_written(tmp_path, monkeypatch):
    import torch

    monkeypatch.chdir(tmp_path)
    torch.set_num_threads(1)
    namespace: dict = {"__name__": "__readme__"}
    for i, block in enumerate(marked_blocks(README.read_text(encoding="utf-8"))):
        exec(compile(block, f"README.md python block {i}", "exec"), namespace)  # noqa: S102 - the README itself
    import spatiallm_rgbb

    assert spatiallm_rgbb.is_wrapped(namespace["fresh"])
    assert (tmp_path / "out" / "adapter" / "rgbb_config.json").is_file()
    assert (tmp_path / "out" / "model" / "rgbb_adapter" / "rgbb_config.json").is_file()
