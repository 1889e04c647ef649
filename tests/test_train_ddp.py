"""2-process DDP (gloo, CPU) with the stock Trainer: no unused-parameter error, identical adapters on both ranks."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

import spatiallm_rgbb as rgbb

from ddp_worker import build_host

WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "ddp_worker.py")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_two_process_ddp_training_keeps_adapters_identical(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), WORKER, "--out", str(tmp_path), "--steps", "3"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]

    infos = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    for info in infos:
        assert info["world_size"] == 2
        assert info["wrapped_type"] == "DistributedDataParallel"
        assert info["find_unused_parameters"] is False  # nothing hidden: every plugin parameter got a gradient
    # the special scenes were trained on: one with no foreground point, one with an empty group
    seen = [g for info in infos for g in info["group_points_per_forward"]]
    assert any(sum(g) == 0 for g in seen), seen
    assert any(sum(g) > 0 and 0 in g for g in seen), seen
    # the logging callback all-reduced its sums: both ranks log the same values, equal to the Trainer's loss
    rows0, rows1 = infos[0]["log_history"], infos[1]["log_history"]
    assert len(rows0) == 3 and [r["loss_total"] for r in rows0] == pytest.approx([r["loss_total"] for r in rows1])
    assert all(r["loss_total"] == pytest.approx(r["loss"], abs=6e-5) for r in rows0)

    a = load_file(str(tmp_path / "rank0.safetensors"))
    b = load_file(str(tmp_path / "rank1.safetensors"))
    assert set(a) == set(b) and any(k.startswith("rgbb.shift.") for k in a)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # trained: the code columns left the seeded start a fresh host of the same seed has
    assert not torch.equal(a["rgbb.code_stem.weight"], rgbb.get_plugin(build_host()).code_stem.weight.detach())
