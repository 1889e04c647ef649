"""2-process DDP training of a wrapped tiny host with the stock Trainer (gloo, CPU), plus the small training
setup shared with the single-process ``test_train_*`` tests (importable: pytest puts tests/ on sys.path).

Launched by ``tests/test_train_ddp.py`` as::

    python -m torch.distributed.run --nproc_per_node 2 --master_port P tests/ddp_worker.py --out DIR

Each rank trains a few steps on scenes that include one with no foreground points and one with an empty group
(``find_unused_parameters=False``: an unused plugin parameter would raise), then writes ``DIR/rank<r>.safetensors``
(its plugin state dict, projector included) and ``DIR/rank<r>.json`` (log history, DDP settings).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, List, Optional, Sequence

os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from scenes import make_scene  # noqa: E402


# large lambdas so the regularizers visibly move the total loss in tests
TEST_LAMBDAS = dict(lambda_ratio=0.5, lambda_budget=0.3, lambda_entropy=0.1)
_TOKENIZER = []


def tokenizer():
    """The offline layout tokenizer, built once per process."""
    if not _TOKENIZER:
        from spatiallm_rgbb.models.tokenizer import build_layout_tokenizer

        _TOKENIZER.append(build_layout_tokenizer())
    return _TOKENIZER[0]


def build_host(seed: int = 0, wrap: bool = True, config=None, **host_kwargs):
    """A tiny reference host (seeded), wrapped with ``config`` (default: the test lambdas)."""
    import spatiallm_rgbb as rgbb
    from spatiallm_rgbb.models.reference import build_reference_host

    host, _ = build_reference_host("tiny", tokenizer=tokenizer(), seed=seed, **host_kwargs)
    if wrap:
        rgbb.wrap(host, config or rgbb.RGBBConfig(**TEST_LAMBDAS))
    return host


def scene_rows(seed: int, n: int = 150, groups: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(n, 12) rows ``[grid, xyz, rgb, code]`` of a random scene (``groups`` default: all four groups)."""
    from spatiallm_rgbb.codes import append_groups

    s = make_scene(n, seed=seed, groups=groups)
    return append_groups(s["rows"], s["groups"])


def answer(i: int, repeat: int = 1) -> str:
    """A short layout text (same token count for every ``i`` < 10 at equal ``repeat``)."""
    return "\n".join(f"wall_{k}=Wall({i},1,0,2,3,0,4,5)" for k in range(repeat))


def make_samples(n: int, points: int = 150, lengths: Sequence[int] = (1,), special: bool = False) -> List[Dict[str, Any]]:
    """``n`` raw samples; answers cycle through ``lengths`` (walls per answer).

    With ``special``: sample 0 has no foreground point (all black), sample 1 no opening point (an empty group).
    """
    out = []
    for i in range(n):
        groups = None
        if special and i == 0:
            groups = torch.zeros(points, dtype=torch.long)
        elif special and i == 1:
            groups = torch.randint(0, 3, (points,), generator=torch.Generator().manual_seed(i))
        out.append({"point_cloud": scene_rows(i, points, groups), "answer": answer(i % 10, lengths[i % len(lengths)])})
    return out


def make_dataset(samples):
    from spatiallm_rgbb.train.data import InMemorySceneDataset

    return InMemorySceneDataset(samples, tokenizer())


def training_args(output_dir: str, **overrides):
    """Small CPU ``TrainingArguments`` (no reporting, no saving unless asked, seeded)."""
    from transformers import TrainingArguments

    kwargs = dict(
        output_dir=output_dir,
        per_device_train_batch_size=2,
        gradient_accumulation_steps=1,
        max_steps=2,
        logging_steps=1,
        learning_rate=1e-3,
        report_to="none",
        use_cpu=True,
        save_strategy="no",
        seed=0,
        disable_tqdm=True,
        dataloader_num_workers=0,
    )
    kwargs.update(overrides)
    return TrainingArguments(**kwargs)


def make_trainer(model, dataset, output_dir: str, callbacks=None, **overrides):
    from transformers import Trainer

    from spatiallm_rgbb.train.data import MinimalSceneCollator

    return Trainer(
        model=model,
        args=training_args(output_dir, **overrides),
        train_dataset=dataset,
        data_collator=MinimalSceneCollator(tokenizer().pad_token_id),
        callbacks=list(callbacks or []),
    )


def train_logs(trainer) -> List[Dict[str, Any]]:
    """The training-loss rows of ``trainer.state.log_history``."""
    return [e for e in trainer.state.log_history if "loss" in e]


def plugin_state(model) -> Dict[str, torch.Tensor]:
    """The plugin's tensors plus the projector's (prefixed), detached CPU copies."""
    import spatiallm_rgbb as rgbb
    from spatiallm_rgbb.train.callback import find_wrapped_host

    plugin = rgbb.get_plugin(model)
    host = find_wrapped_host(model)
    out = {f"rgbb.{k}": v.detach().cpu().clone() for k, v in plugin.state_dict().items()}
    out.update({f"point_proj.{k}": v.detach().cpu().clone() for k, v in host.point_proj.state_dict().items()})
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", required=True)
    parser.add_argument("--steps", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    from safetensors.torch import save_file

    from spatiallm_rgbb.train import RGBBLoggingCallback

    rank = int(os.environ.get("RANK", "0"))
    host = build_host(seed=0)
    # 4 scenes, batch 1 per rank: over 2 epochs every rank meets the all-black scene or the one with an empty group
    dataset = make_dataset(make_samples(4, points=250, lengths=(1, 2), special=True))
    trainer = make_trainer(
        host, dataset, os.path.join(args.out, "run"), callbacks=[RGBBLoggingCallback()],
        per_device_train_batch_size=1, max_steps=args.steps, ddp_backend="gloo", ddp_find_unused_parameters=False,
    )
    seen_groups: List[List[int]] = []  # per training forward on this rank: points per group in its scene(s)

    def record(module, args_, kwargs, output):
        if module.training and kwargs.get("point_clouds") is not None:
            clouds = kwargs["point_clouds"]
            codes = clouds[..., 9:12].reshape(-1, 3)
            codes = codes[~torch.isnan(codes).any(dim=1)]
            seen_groups.append([int(x) for x in (codes > 0).sum(dim=0)])

    handle = host.register_forward_hook(record, with_kwargs=True)
    trainer.train()
    handle.remove()
    wrapped = trainer.model_wrapped
    info = {
        "rank": rank,
        "world_size": trainer.args.world_size,
        "wrapped_type": type(wrapped).__name__,
        "find_unused_parameters": bool(getattr(wrapped, "find_unused_parameters", True)),
        "log_history": train_logs(trainer),
        "group_points_per_forward": seen_groups,
    }
    save_file({k: v.contiguous() for k, v in plugin_state(host).items()}, os.path.join(args.out, f"rank{rank}.safetensors"))
    with open(os.path.join(args.out, f"rank{rank}.json"), "w") as f:
        json.dump(info, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
