#!/usr/bin/env python3
"""Golden fixtures for the SmolVLA, π0 and π0.5 action experts, produced by LeRobot 0.4.4's own
modules (tools/lerobot_vla.py loads them; tools/lerobot_prefix_obs.py runs the prefix).

    /work/pyenv-lerobot/bin/python tools/make_vla_fixtures.py --family smolvla
    /work/pyenv-openpi/bin/python  tools/make_vla_fixtures.py --family pi0
    /work/pyenv-openpi/bin/python  tools/make_vla_fixtures.py --family pi05

Deterministic (seeded) and rerunnable; writes tests/fixtures/<family>/ (see tools/README.md):

    f32/  config.json model.safetensors (+ vlm_config.json | gemma_variants.json)   float32
    bf16/ the same model, every tensor bf16-rounded (π0/π0.5: LeRobot's own bf16 layout, the
          norm weights kept in f32 as to_bfloat16_for_selected_params does)
    cases.json, cases.safetensors        OBS inputs, noise and expected actions per case
    prefix_batch.safetensors             the raw prefix inputs (LeRobot batch) of the f32/bf16 cases,
                                         for the prefix helper's test

Every expected output is LeRobot's: the prefix pass is `sample_actions`' own (captured), the
velocity is the upstream `denoise_step`; the guided Euler loop and the identity-attention patch are
applied around them (lerobot_vla.sample / incoherent_attention). The references run in float32
(bf16 checkpoints upcast on load, as the engine does). Nothing is written if a self-check fails.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import lerobot_prefix_obs as po  # noqa: E402
import lerobot_vla as lv  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SEEDS = {"smolvla": 20251021, "pi0": 20251022, "pi05": 20251023}
T_CHUNK, A_MAX, A_REAL, S_MAX, S_REAL = 6, 7, 6, 5, 4
N_STEPS = 10

# --------------------------------------------------------------------------------------
# Tiny configs with the real structure
# --------------------------------------------------------------------------------------

TINY_SMOLVLM = dict(
    # SmolVLM2's structure (Llama text model with GQA and an explicit head_dim, SigLIP-like vision
    # tower, pixel-shuffle connector); hidden 32 != heads*head_dim 64 on purpose.
    text_config=dict(model_type="llama", vocab_size=64, hidden_size=32, intermediate_size=64,
                     num_hidden_layers=6, num_attention_heads=4, num_key_value_heads=2, head_dim=16,
                     rms_norm_eps=1e-5, rope_theta=100000.0, max_position_embeddings=128,
                     tie_word_embeddings=False, attention_bias=False, pad_token_id=0),
    vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                       image_size=32, patch_size=8, num_channels=3),
    scale_factor=2, image_token_id=63, pad_token_id=0,
)

GEMMA_TINY = {
    # LeRobot's GemmaConfig fields (width, depth, mlp_dim, num_heads, num_kv_heads, head_dim);
    # MQA (1 KV head) and head_dim shared by VLM and expert, as in gemma_2b / gemma_300m.
    "acg_tiny_vlm": dict(width=48, depth=4, mlp_dim=96, num_heads=4, num_kv_heads=1, head_dim=16),
    "acg_tiny_expert": dict(width=32, depth=4, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16),
}
PI_PREFIX_SIDE = dict(vocab_size=64, vision=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                                 num_attention_heads=2, patch_size=14))
IMG = {"smolvla": 32, "pi0": 28, "pi05": 28}
LANG_LEN = {"smolvla": 6, "pi0": 6, "pi05": 9}


def features(ns, family):
    T = ns.types
    img = (3, IMG[family], IMG[family])
    # π0.5's model ignores observation.state (its preprocessor tokenizes it); the feature stays, as
    # in LeRobot's π0.5 configs.
    inp = {"observation.state": T.PolicyFeature(T.FeatureType.STATE, (S_REAL,))}
    inp["observation.images.top"] = T.PolicyFeature(T.FeatureType.VISUAL, img)
    inp["observation.images.wrist"] = T.PolicyFeature(T.FeatureType.VISUAL, img)
    out = {"action": T.PolicyFeature(T.FeatureType.ACTION, (A_REAL,))}
    return inp, out


def make_config(ns, family, dtype="float32"):
    inp, out = features(ns, family)
    common = dict(chunk_size=T_CHUNK, n_action_steps=T_CHUNK, max_state_dim=S_MAX, max_action_dim=A_MAX,
                  input_features=inp, output_features=out, device="cpu",
                  tokenizer_max_length=LANG_LEN[family])
    if family == "smolvla":
        return ns.Config(num_steps=N_STEPS, vlm_model_name="acg-fixtures/tiny-smolvlm", load_vlm_weights=False,
                         num_vlm_layers=4, num_expert_layers=-1, self_attn_every_n_layers=2,
                         expert_width_multiplier=0.75, resize_imgs_with_padding=(IMG[family], IMG[family]),
                         attention_mode="cross_attn", **common)
    cfg = ns.Config(num_inference_steps=N_STEPS, image_resolution=(IMG[family], IMG[family]), dtype=dtype,
                    paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", **common)
    # LeRobot's __post_init__ accepts only its two variant names; the test-size ones are set after
    # (their sizes are in gemma_variants.json next to config.json).
    cfg.paligemma_variant, cfg.action_expert_variant = "acg_tiny_vlm", "acg_tiny_expert"
    return cfg


def extras(family):
    if family == "smolvla":
        vc = lv.smolvlm_config_from_dict(TINY_SMOLVLM)
        return dict(vlm_config=vc), {lv.SMOLVLM_CONFIG_FILE: vc.to_dict()}
    meta = {"note": "test-size Gemma variants (LeRobot's get_gemma_config fields) named by config.json's "
                    "paligemma_variant / action_expert_variant; prefix_side = sizes of the prefix-only parts "
                    "(vocab, vision tower) that PaliGemmaWithExpertModel hard-codes for the real model",
            "variants": GEMMA_TINY, "prefix_side": PI_PREFIX_SIDE}
    return dict(variants=GEMMA_TINY, tiny_vision=PI_PREFIX_SIDE), {lv.GEMMA_VARIANTS_FILE: meta}


def init_random_(policy, family, gen):
    """Seeded init, O(1) activations: weights N(0, 1/fan_in) (residual outputs o_proj/down_proj and
    the vision/VLM side 0.5×), biases N(0, 0.05²); RMSNorm weights 1 + N(0, 0.1²) for Llama-style
    (SmolVLA, y = w·n) and N(0, 0.1²) for Gemma-style (π0, y = (1+w)·n); adaRMS dense N(0, 0.25/in)
    with bias N(0, 0.1²) and +1 on the gate third; vision LayerNorm weights 1 + N(0, 0.1²)."""
    gemma_style = family != "smolvla"
    with torch.no_grad():
        for name, p in policy.named_parameters():
            def rn(std):
                return torch.randn(p.shape, generator=gen, dtype=torch.float32) * std
            vision = "vision" in name or "connector" in name or "multi_modal_projector" in name
            if p.ndim >= 2:
                fan_in = p[0].numel()
                small = name.endswith(("o_proj.weight", "down_proj.weight")) or ".dense." in name
                p.copy_(rn((0.5 if small else 1.0) / math.sqrt(fan_in)))
            elif ".dense.bias" in name:
                b = rn(0.1)
                w = p.shape[0] // 3
                b[2 * w:] += 1.0  # adaRMS gate ~ 1: residual branches stay alive
                p.copy_(b)
            elif name.endswith("bias"):
                p.copy_(rn(0.05))
            elif name.endswith("weight"):
                rms = any(s in name for s in ("input_layernorm", "post_attention_layernorm", "norm.weight"))
                if gemma_style and rms and not vision:
                    p.copy_(rn(0.1))
                else:
                    p.copy_(1.0 + rn(0.1))
            else:
                raise RuntimeError(f"unhandled parameter {name}")


def to_bf16_policy(ns, family, policy32):
    """bf16 checkpoint of the same model: SmolVLA every tensor bf16; π0/π0.5 LeRobot's own bf16
    precision (PaliGemmaWithExpertModel.to_bfloat16_for_selected_params: all bf16, then the norm
    weights and vision patch/pos embeddings back to f32, holding bf16-rounded values)."""
    import copy
    p = copy.deepcopy(policy32)
    if family == "smolvla":
        p.to(torch.bfloat16)
    else:
        p.config.dtype = "bfloat16"
        p.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
        for name in ("action_in_proj", "action_out_proj", "state_proj", "action_time_mlp_in",
                     "action_time_mlp_out", "time_mlp_in", "time_mlp_out"):
            m = getattr(p.model, name, None)
            if m is not None:
                m.to(torch.bfloat16)
    return p


# --------------------------------------------------------------------------------------
# Prefix inputs (LeRobot batches, after the preprocessor)
# --------------------------------------------------------------------------------------


def make_batch(family, gen, B=2, lang_valid=(4, None), lang_len=None, wrist_pad=(False, True),
               drop_wrist=False):
    H = IMG[family]
    L = lang_len or LANG_LEN[family]
    b = {"observation.images.top": torch.rand(B, 3, H, H, generator=gen)}
    if not drop_wrist:
        b["observation.images.wrist"] = torch.rand(B, 3, H, H, generator=gen)
        if family == "smolvla":
            # SmolVLA honours per-item image padding masks: item 1's wrist camera is padding.
            b["observation.images.wrist_padding_mask"] = torch.tensor([not w for w in wrist_pad[:B]])
    b["observation.state"] = torch.randn(B, S_REAL, generator=gen) * 0.5
    b["observation.language.tokens"] = torch.randint(1, 60, (B, L), generator=gen)
    m = torch.ones(B, L, dtype=torch.bool)
    for i, nv in enumerate(lang_valid[:B]):
        if nv is not None:
            m[i, nv:] = False
    b["observation.language.attention_mask"] = m
    return b


def obs_from(family, d):
    st = d.get("state")
    return lv.Obs(d["prefix_keys"], d["prefix_values"], d["prefix_mask"], st[:, :S_REAL] if st is not None else None)


def obs_uncond(d, base):
    return lv.Obs(d["prefix_keys_uncond"], d["prefix_values_uncond"], d["prefix_mask_uncond"], base.state)


# --------------------------------------------------------------------------------------
# Checks
# --------------------------------------------------------------------------------------


class Checks:
    def __init__(self):
        self.failed = []

    def check(self, name, ok, detail=""):
        print(f"  [{'ok' if ok else 'FAIL'}] {name} {detail}")
        if not ok:
            self.failed.append(name)


def rel(a, b):
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


def maxabs(a, b):
    return float((a - b).abs().max())


# --------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------


def run(family: str, out: Path) -> None:
    ns = lv.load_family(family)
    gen = torch.Generator().manual_seed(SEEDS[family])
    torch.manual_seed(SEEDS[family])
    build_kw, extra_files = extras(family)
    cfg = make_config(ns, family)
    pol = lv.build_policy(ns, cfg, **build_kw).eval()
    init_random_(pol, family, gen)
    pol16 = to_bf16_policy(ns, family, pol)

    tmp = out.with_name(out.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    lv.save_policy(pol, tmp / "f32", extra_files)
    lv.save_policy(pol16, tmp / "bf16", extra_files)
    # References: the written folders loaded back (bf16 upcast to f32), as the engine reads them.
    _, m32 = lv.load_policy(tmp / "f32")
    _, m16 = lv.load_policy(tmp / "bf16")
    C = Checks()
    print(f"{family}: checks")

    # bf16 checkpoint = f32 rounded (tensor by tensor), and only config.dtype differs (π0).
    with safe_open(str(tmp / "f32" / "model.safetensors"), "pt") as f32f, \
            safe_open(str(tmp / "bf16" / "model.safetensors"), "pt") as f16f:
        k32, k16 = set(f32f.keys()), set(f16f.keys())
        ok = k32 == k16
        worst = 0.0
        dtypes = {}
        for k in sorted(k32 & k16):
            a, b = f32f.get_tensor(k), f16f.get_tensor(k)
            dtypes[str(b.dtype)] = dtypes.get(str(b.dtype), 0) + 1
            if a.is_floating_point():
                ok &= torch.equal(a.to(torch.bfloat16).float(), b.float())
                worst = max(worst, float((a - b.float()).abs().max()))
        C.check("bf16 checkpoint == f32 rounded to bf16, same tensor names", ok, f"(dtypes {dtypes})")
        n_tensors = len(k32)

    cases, tensors = [], {}
    sa = lv.self_attention_layers(m32, family)
    dflt = lv.default_acg_layers(m32, family)
    other = {"smolvla": [0, 2], "pi0": [1, 3], "pi05": [0, 3]}[family]
    print(f"  self-attention (perturbable) layers {sa}, default ACG layers {dflt}, other set {other}")

    batch = make_batch(family, gen)
    batch_u = make_batch(family, gen, lang_valid=(2, 1), lang_len=3)  # CFG: a short (mostly empty) prompt
    for k in list(batch_u):
        if k.startswith("observation.images") or k == "observation.state":
            batch_u[k] = batch[k]  # same images and state, other language
    obs_d = po.prefix_obs(m32, batch, batch_u)
    obs = obs_from(family, obs_d)
    obs_u = obs_uncond(obs_d, obs)
    obs16_d = po.prefix_obs(m16, batch)
    obs16 = obs_from(family, obs16_d)
    B, P = obs.mask.shape
    L, _, _, KVH, HD = obs.keys.shape
    print(f"  prefix: L={L} B={B} P={P} kv_heads={KVH} head_dim={HD}; mask valid per item "
          f"{obs.mask.sum(1).tolist()}; uncond P={obs_u.mask.shape[1]}")
    noise = torch.randn(B, T_CHUNK, A_MAX, generator=gen)
    noise_e = torch.cat([noise, torch.randn(B, T_CHUNK, A_MAX, generator=gen)])  # ensemble draws 0, 1

    # 1. The OBS contract: replaying the captured K/V + mask (+ state) through the upstream
    #    denoise_step reproduces LeRobot's full sample_actions bit-for-bit.
    inputs = po.prefix_inputs(m32, batch)
    if family == "smolvla":
        full = m32.model.sample_actions(noise=noise.clone(), **inputs)
    else:
        full = m32.model.sample_actions(noise=noise.clone(), num_steps=N_STEPS, **inputs)
    van = lv.sample(m32, family, obs, noise, N_STEPS)
    C.check("OBS replay == LeRobot sample_actions (bit-for-bit)", torch.equal(van, full), f"max {maxabs(van, full):.2e}")
    if family == "smolvla":
        # keys post-RoPE: the captured cache equals apply_rope of the VLM layer-0 k_proj output.
        vwe = m32.model.vlm_with_expert
        emb, pad, att = m32.model.embed_prefix(inputs["images"], inputs["img_masks"], inputs["lang_tokens"],
                                               inputs["lang_masks"], state=inputs["state"])
        lay = vwe.get_vlm_model().text_model.layers[0]
        k0 = lay.self_attn.k_proj(lay.input_layernorm(emb)).view(B, P, -1, HD)
        pos = torch.cumsum(pad, dim=1) - 1
        C.check("prefix_keys[0] == apply_rope(k_proj(norm(prefix)), cumsum(mask)-1)",
                torch.allclose(ns.expert_mod.apply_rope(k0, pos), obs.keys[0], atol=1e-6))

    # 2. B = 2 equals each item alone (from the batched OBS, and from a B = 1 prefix pass).
    worst_item = 0.0
    for b in range(B):
        alone = lv.sample(m32, family, obs.item(b), noise[b:b + 1], N_STEPS)
        worst_item = max(worst_item, maxabs(alone, van[b:b + 1]))
        sub = {k: v[b:b + 1] for k, v in batch.items()}
        ob = obs_from(family, po.prefix_obs(m32, sub))
        worst_item = max(worst_item, maxabs(ob.keys, obs.keys[:, b:b + 1]))
    C.check("B=2 == items alone (OBS rows and B=1 prefix passes)", worst_item < 1e-5, f"max {worst_item:.2e}")

    # 3. Padding changes nothing: garbage in the masked prefix rows, and item 0 with its padding removed.
    g = torch.Generator().manual_seed(1)
    kk, vv = obs.keys.clone(), obs.values.clone()
    holes = ~obs.mask
    kk[:, holes] = torch.randn(kk[:, holes].shape, generator=g) * 100
    vv[:, holes] = torch.randn(vv[:, holes].shape, generator=g) * 100
    garb = lv.sample(m32, family, lv.Obs(kk, vv, obs.mask, obs.state), noise, N_STEPS)
    C.check("garbage K/V in masked prefix rows changes nothing", maxabs(garb, van) < 1e-6, f"max {maxabs(garb, van):.2e}")
    nv = int(batch["observation.language.attention_mask"][0].sum())
    trimmed = {k: v[0:1] for k, v in batch.items()}
    trimmed["observation.language.tokens"] = trimmed["observation.language.tokens"][:, :nv]
    trimmed["observation.language.attention_mask"] = trimmed["observation.language.attention_mask"][:, :nv]
    ot = obs_from(family, po.prefix_obs(m32, trimmed))
    a_t = lv.sample(m32, family, ot, noise[0:1], N_STEPS)
    C.check("item 0 without its padding == padded item 0", maxabs(a_t, van[0:1]) < 1e-5,
            f"(P {ot.mask.shape[1]} vs {P}) max {maxabs(a_t, van[0:1]):.2e}")

    # 4. Guidance self-consistency.
    acg1 = lv.sample(m32, family, obs, noise, N_STEPS, "acg", 1.0, dflt)
    C.check("ACG s=1 == vanilla bit-for-bit", torch.equal(acg1, van))
    acg = lv.sample(m32, family, obs, noise, N_STEPS, "acg", 3.0, dflt)
    inc = lv.sample(m32, family, obs, noise, N_STEPS, "incoherent", 1.0, dflt)
    van_again = lv.sample(m32, family, obs, noise, N_STEPS)
    C.check("attention restored after the incoherent pass", torch.equal(van_again, van))
    C.check("ACG / incoherent differ from vanilla (rel > 1e-2)", rel(acg, van) > 1e-2 and rel(inc, van) > 1e-2,
            f"(acg {rel(acg, van):.3f}, incoherent {rel(inc, van):.3f})")
    none = lv.sample(m32, family, obs, noise, N_STEPS, "incoherent", 1.0, [])
    C.check("incoherent with no layers == vanilla", torch.equal(none, van))
    if family == "smolvla":
        try:
            lv.sample(m32, family, obs, noise, 1, "acg", 3.0, [1])
            C.check("a cross-attention layer is rejected", False)
        except ValueError as e:
            C.check("a cross-attention layer is rejected", "not self-attention" in str(e))
    cfg_same = lv.sample(m32, family, obs, noise, N_STEPS, "cfg", 3.0, obs_uncond=obs)
    C.check("CFG with uncond = cond == vanilla", maxabs(cfg_same, van) < 1e-6, f"max {maxabs(cfg_same, van):.2e}")
    ens = lv.sample(m32, family, obs, noise_e, N_STEPS, "ensemble", n=2)
    per = (van + lv.sample(m32, family, obs, noise_e[B:], N_STEPS)) / 2
    C.check("ensemble (one n·B batch) == mean of per-draw runs", maxabs(ens, per) < 1e-5, f"max {maxabs(ens, per):.2e}")
    van16 = lv.sample(m16, family, obs16, noise, N_STEPS)
    C.check("bf16 model close to f32 but not equal", 0 < rel(van16, van) < 0.1, f"(rel {rel(van16, van):.4f})")

    # The identity map, checked on the module boundary: in the first perturbed layer the input of
    # o_proj for every action row is that row's own v_proj output (query head h reads kv head
    # h // groups); π0's state row keeps the input of the normal pass.
    lay = lv.expert_layers(m32, family)[dflt[0]]
    rec = {}
    hooks = [lay.self_attn.v_proj.register_forward_hook(lambda m, i, o: rec.__setitem__("v", o)),
             lay.self_attn.o_proj.register_forward_pre_hook(lambda m, i: rec.__setitem__("o_in", i[0]))]
    t1 = torch.full((B,), 0.7)
    try:
        lv.velocity(m32, family, obs, noise, t1)
        o_normal = rec["o_in"]
        with lv.incoherent_attention(m32, family, [dflt[0]]):
            lv.velocity(m32, family, obs, noise, t1)
    finally:
        for h in hooks:
            h.remove()
    Bq, S, _ = rec["o_in"].shape
    heads = rec["o_in"].shape[-1] // HD
    v = rec["v"].view(Bq, S, KVH, 1, HD).expand(Bq, S, KVH, heads // KVH, HD).reshape(Bq, S, heads * HD)
    row0 = 1 if family == "pi0" else 0
    ok = torch.equal(rec["o_in"][:, row0:], v[:, row0:])
    if row0:
        ok &= torch.equal(rec["o_in"][:, :row0], o_normal[:, :row0])
    C.check(f"identity attention in layer {dflt[0]}: o_proj input of action rows == own V"
            + (", state row unchanged" if row0 else ""), ok)

    # --------------------------------------------------------------------------------------
    # Cases
    # --------------------------------------------------------------------------------------
    def add(name, model, guidance, o, nz, actions, scale=1.0, layers=(), steps=N_STEPS, n=1, ou=None, note=None):
        if "." in name:
            raise ValueError(name)
        c = dict(name=name, model=model, guidance=guidance, scale=scale, blocks=list(layers), steps=steps,
                 n=n, batch=o.batch, prefix_len=int(o.mask.shape[1]))
        tensors[f"{name}.prefix_keys"] = o.keys
        tensors[f"{name}.prefix_values"] = o.values
        tensors[f"{name}.prefix_mask"] = o.mask.to(torch.uint8)
        if family == "pi0":
            tensors[f"{name}.state"] = o.state
            c["state_dim"] = int(o.state.shape[1])
        if ou is not None:
            tensors[f"{name}.prefix_keys_uncond"] = ou.keys
            tensors[f"{name}.prefix_values_uncond"] = ou.values
            tensors[f"{name}.prefix_mask_uncond"] = ou.mask.to(torch.uint8)
            c["prefix_len_uncond"] = int(ou.mask.shape[1])
        tensors[f"{name}.noise"] = nz
        tensors[f"{name}.actions"] = actions
        if note:
            c["note"] = note
        cases.append(c)

    s2 = {"smolvla": 2.0, "pi0": 1.5, "pi05": 2.5}[family]
    add("vanilla_b2", "f32", "vanilla", obs, noise, van, note="prefix captured from prefix_batch 'batch'")
    add("vanilla_b1", "f32", "vanilla", obs.item(1), noise[1:2], van[1:2].clone(), note="item 1 of vanilla_b2 alone")
    add("acg_b2", "f32", "acg", obs, noise, acg, 3.0, dflt, note="default ACG layers")
    acg_o = lv.sample(m32, family, obs, noise, N_STEPS, "acg", s2, other)
    add(f"acg_b2_s{str(s2).replace('.', 'p')}_layers_{'_'.join(map(str, other))}", "f32", "acg", obs, noise, acg_o, s2, other)
    add("acg_b2_s1", "f32", "acg", obs, noise, acg1, 1.0, dflt, note="== vanilla_b2 bit-for-bit")
    add("incoherent_b2", "f32", "incoherent", obs, noise, inc, 1.0, dflt)
    acg4 = lv.sample(m32, family, obs, noise, 4, "acg", 3.0, dflt)
    add("acg_b2_4steps", "f32", "acg", obs, noise, acg4, 3.0, dflt, steps=4)
    cfg3 = lv.sample(m32, family, obs, noise, N_STEPS, "cfg", 3.0, obs_uncond=obs_u)
    add("cfg_b2_s3", "f32", "cfg", obs, noise, cfg3, 3.0, ou=obs_u,
        note="uncond prefix = same images/state, prompt prefix_batch 'uncond'")
    add("ensemble_b2_n2", "f32", "ensemble", obs, noise_e, ens, n=2, note="noise [n·B,T,A] draw-major; draw 0 = vanilla_b2's")
    add("bf16_vanilla_b2", "bf16", "vanilla", obs16, noise, van16, note="prefix of the bf16 model (prefix_batch 'batch')")
    acg16 = lv.sample(m16, family, obs16, noise, N_STEPS, "acg", 3.0, dflt)
    add("bf16_acg_b2", "bf16", "acg", obs16, noise, acg16, 3.0, dflt)
    if family != "smolvla":
        nw = {k: v for k, v in batch.items() if "wrist" not in k}
        onw = obs_from(family, po.prefix_obs(m32, nw))
        a_nw = lv.sample(m32, family, onw, noise, N_STEPS)
        add("vanilla_b2_no_wrist", "f32", "vanilla", onw, noise, a_nw,
            note="wrist camera absent: its image tokens are masked (zeros in the middle of prefix_mask)")
        C.check("missing camera: mask has holes", bool((~onw.mask[:, :onw.mask.shape[1] // 2]).any()))

    for c in cases:  # every non-trivial case differs from vanilla
        if c["name"] not in ("vanilla_b2", "vanilla_b1", "acg_b2_s1") and c["model"] == "f32" \
                and c["batch"] == 2 and "no_wrist" not in c["name"]:
            r = rel(tensors[c["name"] + ".actions"], van)
            if r < 1e-3:
                C.check(f"{c['name']} differs from vanilla", False, f"rel {r:.2e}")
    for k, t in tensors.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            C.check(f"{k} finite", False)

    if C.failed:
        print(f"ABORT: {len(C.failed)} check(s) failed: {C.failed}; nothing written to {out}")
        for f in tmp.rglob("*"):
            if f.is_file():
                f.unlink()
        sys.exit(1)

    tensors = {k: v.detach().clone().contiguous() for k, v in tensors.items()}
    save_file(tensors, str(tmp / "cases.safetensors"), metadata={"family": family})
    with open(tmp / "cases.json", "w") as f:
        json.dump(cases, f, indent=1)
        f.write("\n")
    pb = {f"batch.{k}": v for k, v in batch.items()}
    pb.update({f"uncond.{k}": v for k, v in batch_u.items()})
    pb = {k: (v.to(torch.uint8) if v.dtype == torch.bool else v).clone().contiguous() for k, v in pb.items()}
    save_file(pb, str(tmp / "prefix_batch.safetensors"))
    # Swap the complete new folder in.
    out.mkdir(parents=True, exist_ok=True)
    import shutil
    for sub in ("f32", "bf16"):
        if (out / sub).exists():
            shutil.rmtree(out / sub)
    for p in tmp.iterdir():
        os.replace(p, out / p.name)
    tmp.rmdir()
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {out} ({len(cases)} cases, {n_tensors} checkpoint tensors, {size / 1e6:.2f} MB)")
    if size > 2e6:
        print("ABORT: fixture folder over 2 MB")
        sys.exit(1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", choices=lv.FAMILIES, required=True)
    ap.add_argument("--out", help="default tests/fixtures/<family>")
    args = ap.parse_args()
    torch.set_num_threads(1)  # deterministic reductions
    out = Path(args.out) if args.out else ROOT / "tests" / "fixtures" / args.family
    with torch.no_grad():
        run(args.family, out)


if __name__ == "__main__":
    main()
