"""The main job end to end on the reference tiny host, in well under a minute on 2 CPU cores.

Build the tiny SpatialLM-compatible host, wrap it in one line, colour a small room from its layout (oracle RGBB),
run a forward, a few stock ``transformers.Trainer`` steps printing each loss term, generate, then save the
adapter and reload it into a fresh host and check the logits match. ``--save_model DIR`` also writes a folder that
``spatiallm-rgbb infer -m DIR`` takes as it is: the trained host and its tokenizer (``save_pretrained``), the code
template the prompts used (``code_template.txt``), the adapter (``rgbb_adapter/``, applied by ``infer``) and the
room (``room.ply``, with open3d). Four steps on random weights write layout-shaped text, not a useful layout.

Run with ``spatiallm-rgbb quickstart`` or ``python examples/quickstart.py``.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path
from typing import Optional

import torch
from transformers import Trainer, TrainerCallback, TrainingArguments

from . import RGBBConfig, last_loss_terms, print_trainable_parameters, save_adapter, unwrap, wrap
from .data import LayoutDataset, PointCloudCollator, SceneRecord
from .data.tiny_scene import tiny_room
from .models.reference import build_reference_host

#: the regularizer weights the quickstart trains with (printed at the start)
QUICKSTART_LAMBDAS = {"lambda_ratio": 0.05, "lambda_budget": 0.05, "lambda_entropy": 0.01}


def run_quickstart(
    out_dir: Optional[str] = None, steps: int = 4, seed: int = 0, verbose: bool = True, threads: Optional[int] = 1,
    save_model: Optional[str] = None,
) -> dict:
    """Run the quickstart; returns what it measured (losses per step, max logit difference after reload, ...).

    ``out_dir``: where the Trainer output and the adapter go; None: a temporary folder, removed at the end
    (``adapter_dir`` in the result then names a folder that no longer exists).
    ``save_model``: also write a folder ``spatiallm-rgbb infer -m`` takes (see the module docstring).
    ``threads``: torch intra-op threads (1 by default: the tiny model is fastest on one thread, and on a busy
    machine several threads spin-wait); None leaves torch's setting alone.
    """
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.perf_counter()
    if threads is not None:
        torch.set_num_threads(int(threads))
    torch.manual_seed(seed)
    out = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="rgbb_quickstart_"))
    try:
        result = _run(out, steps, seed, say, t0, keep=out_dir is not None, save_model=save_model)
        say(f"done in {result['seconds']:.1f} s")
        return result
    finally:
        if out_dir is None:
            shutil.rmtree(out, ignore_errors=True)


def _run(out: Path, steps: int, seed: int, say, t0: float, keep: bool, save_model: Optional[str] = None) -> dict:
    """The quickstart's steps (see the module docstring); ``out`` exists and is the caller's to clean up.

    One straight script of six numbered steps, kept in one function so it reads like the README (over 80 lines).
    """
    verbose = say is print

    # 1. a loaded host (here: the reference tiny host with random weights) and ONE line to wrap it
    model, tokenizer = build_reference_host("tiny", seed=seed)
    say("regularizer weights: " + ", ".join(f"{k} {v}" for k, v in QUICKSTART_LAMBDAS.items())
        + " (loss = L_AR + lambda_ratio * ratio + lambda_budget * budget - lambda_entropy * entropy)")
    model = wrap(model, RGBBConfig(**QUICKSTART_LAMBDAS))
    print_trainable_parameters(model) if verbose else None

    # 2. a small room coloured from its layout (oracle RGBB), preprocessed like SpatialLM
    room = tiny_room(step=0.12, seed=seed)
    records = [SceneRecord(f"room_{i}", points=room.points, colors=room.colors, layout=room.layout_text) for i in range(2)]
    dataset = LayoutDataset(records, tokenizer, code_source="oracle")
    sample = dataset[0]
    counts = (sample["point_clouds"][:, 9:] > 0).sum(0).tolist()
    say(f"scene: {sample['point_clouds'].shape[0]} voxels; furniture/wall/opening voxels {counts}; "
        f"{sample['input_ids'].shape[0]} tokens")

    # 3. a forward with the coloured cloud
    collator = PointCloudCollator(tokenizer.pad_token_id)
    batch = collator([sample])
    model.train()
    loss = model(**batch).loss
    terms = last_loss_terms(model)
    say(f"forward: loss {loss.detach().item():.4f} = L_AR {terms['loss_ar'].detach().item():.4f} "
        "+ ratio/budget/entropy terms")

    # 4. a few stock HF Trainer steps, printing each loss term
    history = []

    class PrintTerms(TrainerCallback):
        def on_step_end(self, args, state, control, **kwargs):
            t = last_loss_terms(model)
            row = {k: float(t[k]) for k in ("loss", "loss_ar", "loss_ratio", "loss_budget", "entropy")}
            history.append(row)
            say(f"  step {state.global_step}: " + "  ".join(f"{k} {v:.4f}" for k, v in row.items()))

    args = TrainingArguments(
        output_dir=str(out / "trainer"), per_device_train_batch_size=2, max_steps=steps, learning_rate=3e-3,
        report_to="none", use_cpu=True, save_strategy="no", logging_steps=1, remove_unused_columns=False,
        seed=seed, disable_tqdm=True,
    )
    Trainer(model=model, args=args, train_dataset=dataset, data_collator=collator, callbacks=[PrintTerms()]).train()

    # 5. generate with the coloured cloud (the untrained tiny model writes layout-shaped noise)
    model.eval()
    prompt_len = len(dataset.prompt_ids)
    prompt = {"input_ids": sample["input_ids"][None, :prompt_len], "attention_mask": sample["attention_mask"][None, :prompt_len]}
    with torch.no_grad():
        generated = model.generate(**prompt, point_clouds=sample["point_clouds"][None], max_new_tokens=24, do_sample=False)
    text = tokenizer.decode(generated[0, prompt_len:], skip_special_tokens=True)
    say(f"generated: {text!r}")

    # 6. save the adapter, reload it into a fresh host, compare logits. The Trainer trained the host's own weights
    #    too (a full fine-tune), so the adapter alone does not reproduce the model: the fresh host first gets the
    #    trained host weights (in real work: model.save_pretrained beside the adapter)
    adapter_dir = save_adapter(model, out / "adapter", host_saved=True)
    fresh, _ = build_reference_host("tiny", tokenizer=tokenizer, seed=seed)
    host_weights = {k: v for k, v in model.state_dict().items() if not k.startswith("rgbb.")}
    with torch.no_grad():
        fresh.load_state_dict(host_weights)
    wrap(fresh, adapter=adapter_dir)
    with torch.no_grad():
        a = model(**prompt, point_clouds=sample["point_clouds"][None]).logits
        b = fresh(**prompt, point_clouds=sample["point_clouds"][None]).logits
    diff = float((a - b).abs().max())
    where = adapter_dir if keep else "a temporary folder (removed at the end; --out keeps it)"
    say(f"saved adapter to {where} ({sorted(p.name for p in adapter_dir.iterdir())}); reload max |dlogit| {diff:.2e}"
        " (host weights copied first: the Trainer trained them too)")
    if save_model is not None:
        _save_for_infer(Path(save_model), model, host_weights, tokenizer, room, say)
    unwrap(model)
    elapsed = time.perf_counter() - t0
    return {"history": history, "reload_max_abs_diff": diff, "generated": text, "adapter_dir": str(adapter_dir),
            "adapter_files": sorted(p.name for p in adapter_dir.iterdir()), "seconds": elapsed}


def _save_for_infer(folder: Path, model, host_weights: dict, tokenizer, room, say) -> None:
    """A folder ``spatiallm-rgbb infer -m`` takes as it is (see the module docstring)."""
    from .train.checkpoint import ADAPTER_SUBDIR

    folder.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(folder), state_dict=host_weights)  # the host alone; the adapter goes beside it
    tokenizer.save_pretrained(str(folder))
    (folder / "code_template.txt").write_text("")  # the prompts above carried no reference code
    save_adapter(model, folder / ADAPTER_SUBDIR, host_saved=True)
    cloud = "-p ROOM.ply"
    try:
        from .data.ply import write_point_cloud

        write_point_cloud(str(folder / "room.ply"), room.points, colors=room.colors)
        cloud = f"-p {folder / 'room.ply'} --layout {folder / 'room_layout.txt'}"
        (folder / "room_layout.txt").write_text(room.layout_text + "\n")
    except ImportError:  # open3d ([io]) not installed: no PLY
        pass
    say(f"saved a model folder for infer to {folder}: spatiallm-rgbb infer {cloud} -o {folder / 'room_pred.txt'} "
        f"-m {folder} --max_new_tokens 64 (four steps on random weights: expect layout-shaped text, not a useful layout)")


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``quickstart`` subcommand; dispatch with :func:`run`."""
    p = subparsers.add_parser("quickstart", help="wrap the tiny reference host, train a few steps, generate, save/reload",
                              description=__doc__)
    p.add_argument("--out", default=None, help="output folder to keep (default: a temporary folder, removed at the end)")
    p.add_argument("--steps", type=int, default=4, help="Trainer steps")
    p.add_argument("--seed", type=int, default=0, help="seed of the host's weights, the room and the Trainer")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the tiny model is fastest on 1)")
    p.add_argument("--save_model", default=None,
                   help="also write a folder for 'spatiallm-rgbb infer -m FOLDER': the trained host, its tokenizer, "
                        "code_template.txt, rgbb_adapter/ and the room as room.ply")
    return p


def run(args: argparse.Namespace) -> int:
    """Run the quickstart; exit code 0 when the reloaded adapter gives identical logits, else 1."""
    result = run_quickstart(args.out, steps=args.steps, seed=args.seed, threads=args.threads,
                            save_model=args.save_model)
    return 0 if result["reload_max_abs_diff"] == 0.0 else 1
