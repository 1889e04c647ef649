"""Check 14: ``apply_lora`` on the real host with the peft that pip resolved, a LoRA train step, bundle round trip.

SpatialLM's environment has no peft, so ``pip install spatiallm-rgbb`` there resolves the newest one beside
transformers 4.46.1; this check runs with whatever is installed and reports its version.
"""

from __future__ import annotations

import tempfile

import torch

from .context import Ctx, expect, maxdiff
from .env import TOL, build_host


def _version(name: str) -> str:
    from importlib.metadata import version

    try:
        return version(name)
    except Exception:  # noqa: BLE001
        return "not installed"


def check_14_lora(c: Ctx) -> str:
    from spatiallm_rgbb.train.lora import apply_lora, load_lora_bundle, save_lora_bundle

    seed = c.seed + 21
    host = build_host(c.spl, c.pc, c.device, seed, projector=c.args.projector)
    c.rgbb.wrap(host)
    peft_model = apply_lora(host, r=4, alpha=8)
    named = dict(peft_model.named_parameters())
    lora = {n: p for n, p in named.items() if "lora_" in n}
    in_backbone = [n for n in lora if ".point_backbone." in n or ".point_proj." in n or ".rgbb." in n]
    trainable = {n for n, p in named.items() if p.requires_grad}
    rgbb_names = {n for n in named if ".rgbb." in n}
    expect(lora and not in_backbone, f"LoRA on {len(lora)} tensors, {len(in_backbone)} outside the LLM")
    code_names = {n for n in rgbb_names if n.endswith("rgbb.code_stem.weight")}
    # train_code_stem="auto": the code columns stay fixed beside the frozen point encoder, the rest trains
    expect(rgbb_names - code_names <= trainable,
           f"rgbb tensors frozen by apply_lora: {sorted(rgbb_names - code_names - trainable)[:3]}")
    expect(code_names and not (code_names & trainable), f"code columns {sorted(code_names)} should stay fixed")
    # one optimiser step through real Sonata + spconv on the training path
    before = {n: p.detach().clone() for n, p in named.items()}
    opt = torch.optim.AdamW([p for p in peft_model.parameters() if p.requires_grad], lr=1e-2)
    peft_model.train()
    torch.manual_seed(c.seed)
    out = peft_model(input_ids=c.ids, attention_mask=c.mask, labels=c.labels, point_clouds=c.pc_col)
    out.loss.backward()
    opt.step()
    changed = {n for n, p in named.items() if not torch.equal(p.detach(), before[n])}
    lora_b_changed = [n for n in changed if "lora_B" in n]
    frozen_changed = [n for n in changed if n not in trainable]
    expect(lora_b_changed, "the train step left every lora_B at its zero init")
    expect(not frozen_changed, f"frozen tensors changed: {frozen_changed[:3]}")
    expect(any(".rgbb." in n for n in changed), "the train step changed no rgbb tensor")
    peft_model.eval()
    ref = c.rgbb  # the plugin package
    with torch.no_grad():
        torch.manual_seed(c.seed)
        a = peft_model(input_ids=c.ids, attention_mask=c.mask, point_clouds=c.pc_col).logits.float()
    with tempfile.TemporaryDirectory() as tmp:
        save_lora_bundle(peft_model, tmp)
        fresh = build_host(c.spl, c.pc, c.device, seed, projector=c.args.projector)  # the same base weights
        restored = load_lora_bundle(fresh, tmp)
        with torch.no_grad():
            torch.manual_seed(c.seed)
            b = restored(input_ids=c.ids, attention_mask=c.mask, point_clouds=c.pc_col).logits.float()
    d = maxdiff(a, b)
    c.numbers["check14"] = {"peft": _version("peft"), "transformers": _version("transformers"),
                            "lora_tensors": len(lora), "trainable_tensors": len(trainable),
                            "changed_by_step": len(changed), "loss": float(out.loss.detach()),
                            "bundle_logit_diff": d, "wrapped": ref.is_wrapped(fresh)}
    expect(d <= TOL, f"logits after the bundle round trip differ by {d:.3g}")
    return (f"peft {_version('peft')}: LoRA on {len(lora)} LLM tensors (none in the encoder / projector / plugin); "
            f"one AdamW step changed {len(changed)} trainable tensors (lora_B included), no frozen one; loss "
            f"{float(out.loss.detach()):.4f}; bundle round trip logits diff {d:.1e}")
