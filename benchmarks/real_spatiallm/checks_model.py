"""Checks 1-5 on the real host: adapter detection, black identity, colour effect, training, generate."""

from __future__ import annotations

import traceback

import torch

from .context import CheckFailed, Ctx, expect, maxdiff
from .env import PROMPT, TOL, sonata_kwargs


def check_1_detect(c: Ctx) -> str:
    from spatiallm_rgbb.adapters import detect_adapter

    det = detect_adapter(c.host.point_backbone)
    plugin = c.wrap()
    stem = c.host.point_backbone.embedding.stem.linear
    expect(type(c.host.point_backbone).__module__ == c.spl.sonata.__name__,
           f"the backbone is {type(c.host.point_backbone)!r}, not SpatialLM's Sonata")
    expect(det.name == "sonata", f"detect_adapter picked {det.name!r}, expected 'sonata'")
    expect(plugin.adapter_name == "sonata", f"wrap() used adapter {plugin.adapter_name!r}, expected 'sonata'")
    expect(plugin.base_in_channels == c.pc["in_channels"] == stem.in_features,
           f"base_in_channels {plugin.base_in_channels}, stem in_features {stem.in_features}")
    expect(plugin.stem_width == c.pc["enc_channels"][0], f"stem width {plugin.stem_width}")
    linears = [m for m in c.host.point_proj.modules() if isinstance(m, torch.nn.Linear)]
    expect(plugin.token_width == c.pc["enc_channels"][-1] == linears[0].in_features,
           f"token width {plugin.token_width}, projector in_features {linears[0].in_features}")
    cls = type(c.host.point_backbone)
    return (f"adapter={plugin.adapter_name} ({cls.__module__}.{cls.__name__}), "
            f"stem {stem.in_features}->{stem.out_features}, tokens {plugin.token_width}->{linears[-1].out_features} "
            f"({type(c.host.point_proj).__name__} projector)")



def check_2_black(c: Ctx) -> str:
    ref2 = c.logits(c.pc2_base, ids=c.ids2, mask=c.mask2)
    ref2_rng = torch.get_rng_state()
    plugin = c.wrap()
    c.randomize_plugin()  # a "trained" plugin: non-zero code stem, router, deltas
    before = dict(plugin.state.calls)
    out = {}
    out["no_code_columns"] = maxdiff(c.logits(c.pc_base), c.ref_logits)
    rng_ok = torch.equal(torch.get_rng_state(), c.ref_rng)
    out["zero_code_columns"] = maxdiff(c.logits(c.pc_black), c.ref_logits)
    rng_ok = rng_ok and torch.equal(torch.get_rng_state(), c.ref_rng)
    out["batch2_nan_padded_zero_codes"] = maxdiff(c.logits(c.pc2_black, ids=c.ids2, mask=c.mask2), ref2)
    rng_ok = rng_ok and torch.equal(torch.get_rng_state(), ref2_rng)
    filtered = plugin.state.calls["filtered"] - before["filtered"]
    c.numbers["check2_max_abs_logit_diff"] = out
    for k, v in out.items():
        expect(v <= TOL, f"{k}: max |logits - unwrapped| = {v:.3g} > {TOL}")
    expect(rng_ok, "the RNG state after an all-black forward differs from the unwrapped host's")
    expect(filtered == 0, f"an all-black input ran {filtered} class-filtered passes")
    return ", ".join(f"{k} {v:.1e}" for k, v in out.items()) + "; RNG stream unchanged; 0 filtered passes"



def check_3_colour(c: Ctx) -> str:
    # (a) default (zero-initialised) plugin: the shift alone already moves the tokens
    c.wrap()
    black = c.projector_input(c.pc_black)
    col = c.projector_input(c.pc_col)
    d_init = maxdiff(col, black)
    c.randomize_plugin()
    single = c.projector_input(c.pc_col)
    d_rand = maxdiff(single, c.projector_input(c.pc_black))
    # a NaN-padded batch of two coloured scenes: scene A's projector input is the one it gets alone
    pair = c.projector_input(c.pc2_col)
    d_pair = maxdiff(pair[: single.shape[0]], single)
    c.unwrap_if_wrapped()
    # (b) known answer: code columns == a real Sonata with in_channels + 3 whose stem holds [W_base | W_code]
    c.wrap(use_shift=False)
    c.randomize_plugin(seed=99, scale=0.5)
    plugin = c.rgbb.get_plugin(c.host)
    kw = sonata_kwargs(c.pc)
    kw["in_channels"] = c.pc["in_channels"] + 3
    if not c.flash:
        kw["enable_flash"] = False
    wide = c.spl.sonata.Sonata(**kw).to(c.device)
    state = {k: v.clone() for k, v in c.host.point_backbone.state_dict().items()}
    key = "embedding.stem.linear.weight"
    state[key] = torch.cat([state[key], plugin.code_stem.weight.detach().to(state[key])], dim=1)
    wide.load_state_dict(state, strict=True)
    c.set_eval(wide)
    rows = c.pc_col[0]
    data = {"coord": rows[:, 3:6].float(), "grid_coord": rows[:, :3].int(), "feat": rows[:, 3:].float(),
            "batch": torch.zeros(rows.shape[0], dtype=torch.long, device=c.device)}
    plain = dict(data)
    plain["feat"] = data["feat"][:, : c.pc["in_channels"]]
    with torch.no_grad():
        torch.manual_seed(c.seed)
        hooked = c.host.point_backbone(dict(data))
        torch.manual_seed(c.seed)
        widened = wide(dict(data))
        torch.manual_seed(c.seed)
        no_code = c.host.point_backbone(plain)
    d_wide = maxdiff(hooked, widened)
    d_code = maxdiff(hooked, no_code)
    scale = float(widened.abs().max())
    c.numbers["check3"] = {"projector_input_change_zero_init": d_init, "projector_input_change_random_plugin": d_rand,
                           "batch2_scene_a_vs_alone": d_pair, "hooked_vs_widened_stem_max_abs": d_wide,
                           "code_effect_on_tokens": d_code, "token_abs_max": scale}
    expect(d_init > 1e-6, f"coloured input left the projector input unchanged at init (max diff {d_init:.3g})")
    expect(d_rand > 1e-6, f"coloured input left the projector input unchanged (random plugin, {d_rand:.3g})")
    expect(d_pair <= TOL, f"scene A in a coloured batch of two differs from scene A alone by {d_pair:.3g}")
    expect(tuple(hooked.shape) == tuple(widened.shape), f"token shapes {tuple(hooked.shape)} vs {tuple(widened.shape)}")
    expect(d_code > 1e-4, f"the code columns did not change the tokens (max diff {d_code:.3g}): the hook is inert")
    expect(d_wide <= TOL * max(1.0, scale), f"feature hook vs widened-stem Sonata: max diff {d_wide:.3g}")
    return (f"projector input moved by {d_init:.3g} (init plugin) / {d_rand:.3g} (random plugin); scene A in a "
            f"coloured batch of 2 == alone ({d_pair:.1e}); feature hook == "
            f"widened-stem Sonata to {d_wide:.1e} (the code moves tokens by {d_code:.3g}, tokens up to {scale:.3g})")



def _loss_with(c: Ctx, param: torch.Tensor, value: torch.Tensor) -> float:
    with torch.no_grad():
        old = param.detach().clone()
        param.copy_(value)
        try:
            return float(c.forward(c.pc_col, labels=c.labels).loss)
        finally:
            param.copy_(old)



def check_4_train(c: Ctx) -> str:
    plugin = c.wrap()
    cfg = plugin.config
    c.set_train()
    out = c.forward(c.pc_col, labels=c.labels, grad=True)
    terms = c.rgbb.last_loss_terms(c.host)
    loss = out.loss
    expect(loss is not None and bool(torch.isfinite(loss)), f"training loss is {loss}")
    for k in ("loss", "loss_ar", "loss_ratio", "loss_budget", "entropy", "routing_mass"):
        expect(k in terms, f"last_loss_terms lacks {k!r} (has {sorted(terms)})")
    recomposed = (terms["loss_ar"] + cfg.lambda_ratio * terms["loss_ratio"] + cfg.lambda_budget * terms["loss_budget"]
                  - cfg.lambda_entropy * terms["entropy"])
    expect(abs(float(recomposed) - float(loss.detach())) <= 1e-5,
           f"loss {float(loss.detach())} != L_AR + regularizers {float(recomposed)}")
    expect(float(terms["loss"]) == float(loss.detach()), "last_loss_terms()['loss'] is not the returned loss")
    try:
        loss.backward()
    except Exception as e:  # noqa: BLE001
        raise CheckFailed(f"backward failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
    missing, nonfinite, zero = [], [], []
    for name, p in plugin.named_parameters():
        if p.grad is None:
            missing.append(name)
        elif not bool(torch.isfinite(p.grad).all()):
            nonfinite.append(name)
        elif float(p.grad.abs().max()) == 0.0:
            zero.append(name)
    expect(not missing, f"no gradient reached {missing}")
    expect(not nonfinite, f"non-finite gradient in {nonfinite}")
    # the router's hidden layer sits behind a zero-initialised output layer: exactly zero gradient at init is right
    unexpected_zero = [n for n in zero if not n.startswith("shift.router.0.")]
    expect(not unexpected_zero, f"zero gradient in {unexpected_zero}")
    backbone_grads = sum(p.grad is not None for p in c.host.point_backbone.parameters())
    # finite-difference check of the code-stem gradient (through the real Sonata and spconv), in eval mode
    c.host.zero_grad(set_to_none=True)
    c.set_eval()
    c.randomize_plugin(seed=7, scale=0.3)
    w = plugin.code_stem.weight
    # the whole gradient, through the filtered passes too (the default prototype_grad="never" leaves the prototypes'
    # dependence on W_code out of autograd, which a finite difference of the loss still sees)
    grad_mode, plugin.config.prototype_grad = plugin.config.prototype_grad, "always"
    out = c.forward(c.pc_col, labels=c.labels, grad=True)
    out.loss.backward()
    g = w.grad.detach().clone()
    gnorm = float(g.norm())
    direction = g / max(gnorm, 1e-30)
    results = []
    for eps in (3e-2, 1e-2):
        up = _loss_with(c, w, w.detach() + eps * direction)
        down = _loss_with(c, w, w.detach() - eps * direction)
        fd = (up - down) / (2 * eps)
        results.append((eps, fd, abs(fd - gnorm) / max(gnorm, 1e-12)))
    plugin.config.prototype_grad = grad_mode
    best = min(r[2] for r in results)
    c.numbers["check4"] = {"loss": float(loss.detach()), "terms": {k: (v.tolist() if torch.is_tensor(v) else v)
                                                           for k, v in terms.items()},
                           "zero_grad_params_at_init": zero, "backbone_params_with_grad": backbone_grads,
                           "code_stem_grad_norm": gnorm,
                           "finite_difference": [{"eps": e, "fd": f, "rel_err": r} for e, f, r in results]}
    expect(best <= 5e-2,
           f"code-stem gradient {gnorm:.4g} vs finite differences {[(e, round(f, 6)) for e, f, _ in results]}")
    return (f"loss {float(loss.detach()):.4f} = L_AR {float(terms['loss_ar']):.4f} + regularizers; grads reach "
            f"{sum(1 for _ in plugin.parameters())} rgbb tensors (zero by construction: {len(zero)}); "
            f"code-stem grad |g|={gnorm:.3g} vs finite difference rel err {best:.1e}")



def check_5_generate(c: Ctx) -> str:
    plugin = c.wrap()
    c.randomize_plugin()
    c.set_eval()
    prompt = torch.tensor([PROMPT], device=c.device)
    mask = torch.ones_like(prompt)
    attn = c.host.config._attn_implementation
    torch.manual_seed(c.seed)
    with torch.no_grad():
        first = c.host(input_ids=prompt, attention_mask=mask, point_clouds=c.pc_col).logits[0, -1].argmax()
    before = dict(plugin.state.calls)
    torch.manual_seed(c.seed)
    with torch.no_grad():
        gen = c.host.generate(input_ids=prompt, attention_mask=mask, point_clouds=c.pc_col, max_new_tokens=4,
                              do_sample=False, pad_token_id=0)
    calls = plugin.state.calls["backbone"] - before["backbone"]
    c.numbers["check5"] = {"attn_implementation": attn, "generated": gen[0, len(PROMPT):].tolist(),
                           "backbone_calls": calls}
    expect(attn == "sdpa", f"the host runs attention {attn!r}, expected 'sdpa'")
    expect(tuple(gen.shape) == (1, len(PROMPT) + 4), f"generate returned shape {tuple(gen.shape)}")
    expect(calls == 1, f"generate called the point encoder {calls} times (expected 1, the prefill)")
    expect(int(gen[0, len(PROMPT)]) == int(first),
           f"first generated token {int(gen[0, len(PROMPT)])} != forward argmax {int(first)}")
    return f"generated {gen[0, len(PROMPT):].tolist()} with {attn}; encoder called once; first token == forward argmax"
