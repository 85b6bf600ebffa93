#!/usr/bin/env python3
"""PyTorch baseline: LeRobot 0.4.4's denoise loop for the SmolVLA / π0 / π0.5 action expert alone,
at real size, with the prefix K/V given (random, as the engine receives them in OBS).

    /work/pyenv-lerobot/bin/python tools/bench_torch_vla.py --family smolvla [--reps 5] [--json]
    /work/pyenv-openpi/bin/python  tools/bench_torch_vla.py --family pi0|pi05 [--reps 5] [--json]

What is timed, per chunk: the Euler loop of `sample_actions` (N steps of the upstream
`denoise_step`: embed_suffix, the expert over the cached prefix, action_out_proj) — vanilla one
evaluation per step, ACG two (coherent + incoherent with identity attention in the default ACG
layers), i.e. the reference code's sequential schedule. The VLM prefix pass is not timed (the
engine does not run it either).

Sizes (the expert and the projections are the real ones; only the prefix side, which the loop
never touches, is shrunk so that the model fits in memory quickly):
  smolvla: SmolVLA-base — VLM text = SmolVLM2-500M's (hidden 960, 15 heads, 5 KV heads, head_dim 64),
           num_vlm_layers 16, expert width 0.75·960 = 720, intermediate 2048, self-attention every
           2nd layer; chunk 50, 10 steps, max_action_dim 32; prefix 241 tokens (3 cameras × 64 +
           48 language + 1 state).
  pi0:     gemma_300m expert (width 1024, 18 layers, MLP 4096, 8 heads, 1 KV head, head_dim 256),
           the prefix cache of gemma_2b's 18 layers (1 KV head, head_dim 256); chunk 50, 10 steps;
           prefix 816 tokens (3 × 256 image tokens + 48 language).
  pi05:    the same expert with adaRMS; prefix 968 tokens (3 × 256 + 200 language incl. state).
Precision: f32, or LeRobot's bf16 (SmolVLA: VLM + expert bf16, projections f32 — what LeRobot runs
when the VLM is loaded in bf16; π0/π0.5: `dtype: bfloat16`, i.e. to_bfloat16_for_selected_params).
Threads: torch.set_num_threads(--threads) (default 2). JSON lines: one object per (precision, guidance).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import lerobot_vla as lv  # noqa: E402

PREFIX = {"smolvla": 241, "pi0": 816, "pi05": 968}


def build(family: str):
    ns = lv.load_family(family)
    T = ns.types
    feats = dict(input_features={"observation.state": T.PolicyFeature(T.FeatureType.STATE, (32,)),
                                 "observation.images.top": T.PolicyFeature(T.FeatureType.VISUAL, (3, 28, 28))},
                 output_features={"action": T.PolicyFeature(T.FeatureType.ACTION, (32,))}, device="cpu")
    if family == "smolvla":
        vc = lv.smolvlm_config_from_dict(dict(
            # SmolVLM2-500M-Video-Instruct's text attention geometry; its MLP / vocab / vision tower
            # (prefix side only) shrunk.
            text_config=dict(model_type="llama", vocab_size=64, hidden_size=960, intermediate_size=64,
                             num_hidden_layers=16, num_attention_heads=15, num_key_value_heads=5, head_dim=64,
                             rms_norm_eps=1e-5, rope_theta=100000.0, max_position_embeddings=8192,
                             tie_word_embeddings=False, pad_token_id=0),
            vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                               image_size=32, patch_size=8),
            scale_factor=2, image_token_id=63, pad_token_id=0))
        cfg = ns.Config(chunk_size=50, n_action_steps=50, num_steps=10, num_vlm_layers=16, num_expert_layers=-1,
                        self_attn_every_n_layers=2, expert_width_multiplier=0.75, load_vlm_weights=False,
                        vlm_model_name="bench/smolvlm2-500m-geometry", **feats)
        pol = lv.build_policy(ns, cfg, vlm_config=vc)
    else:
        cfg = ns.Config(chunk_size=50, n_action_steps=50, num_inference_steps=10, image_resolution=(28, 28),
                        paligemma_variant="gemma_2b", action_expert_variant="gemma_300m", **feats)
        cfg.paligemma_variant = "bench_gemma_2b_cache"
        variants = {"bench_gemma_2b_cache": dict(width=64, depth=18, mlp_dim=64, num_heads=8, num_kv_heads=1,
                                                 head_dim=256)}
        side = dict(vocab_size=64, vision=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                               num_attention_heads=2, patch_size=14))
        pol = lv.build_policy(ns, cfg, variants=variants, tiny_vision=side)
    return pol.eval()


def to_bf16(pol, family):
    if family == "smolvla":
        pol.model.vlm_with_expert.to(torch.bfloat16)
    else:
        pol.config.dtype = "bfloat16"
        pol.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
    return pol


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", choices=lv.FAMILIES, required=True)
    ap.add_argument("--precision", default="f32,bf16")
    ap.add_argument("--guidance", default="vanilla,acg")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--prefix-len", type=int)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    fam = args.family
    P = args.prefix_len or PREFIX[fam]
    with contextlib.redirect_stdout(sys.stderr):  # LeRobot prints progress; stdout stays JSON lines
        pol = build(fam)
    layers = lv.default_acg_layers(pol, fam)
    n_exp = sum(p.numel() for n, p in pol.named_parameters()
                if "lm_expert" in n or "gemma_expert.model" in n or not ("vlm" in n or "paligemma" in n))
    for prec in args.precision.split(","):
        if prec == "bf16":
            pol = to_bf16(pol, fam)
        elif prec != "f32":
            raise SystemExit(f"unknown precision {prec}")
        dt = lv.kv_dtype(pol, fam)
        L = len(lv.expert_layers(pol, fam)) if fam != "smolvla" else pol.model.vlm_with_expert.num_vlm_layers
        if fam == "smolvla":
            tc = pol.model.vlm_with_expert.config.text_config
            kvh, hd = tc.num_key_value_heads, tc.head_dim
        else:
            kvh, hd = 1, 256
        B = args.batch
        keys = torch.randn(L, B, P, kvh, hd).to(dt)
        vals = torch.randn(L, B, P, kvh, hd).to(dt)
        obs = lv.Obs(keys, vals, torch.ones(B, P, dtype=torch.bool),
                     torch.randn(B, 32) if fam == "pi0" else None)
        noise = torch.randn(B, pol.config.chunk_size, pol.config.max_action_dim)
        res = {}
        for g in args.guidance.split(","):
            kw = dict(guidance=g, scale=3.0, layers=layers) if g == "acg" else dict(guidance=g)
            lv.sample(pol, fam, obs, noise, args.steps, **kw)  # warm-up
            ts = []
            for _ in range(args.reps):
                t0 = time.perf_counter()
                lv.sample(pol, fam, obs, noise, args.steps, **kw)
                ts.append((time.perf_counter() - t0) * 1e3)
            ts.sort()
            p50 = statistics.median(ts)
            p95 = ts[min(len(ts) - 1, int(round(0.95 * (len(ts) - 1))))]
            res[g] = p50
            rec = {"family": fam, "precision": prec, "guidance": g, "blocks": layers if g == "acg" else [],
                   "steps": args.steps, "chunk": pol.config.chunk_size, "prefix_len": P, "batch": B,
                   "threads": args.threads, "reps": args.reps, "p50_ms": round(p50, 1), "p95_ms": round(p95, 1),
                   "ratio_to_vanilla": round(p50 / res["vanilla"], 3) if "vanilla" in res else None,
                   "expert_params_M": round(n_exp / 1e6, 1), "torch": torch.__version__}
            if args.json:
                print(json.dumps(rec), flush=True)
            else:
                print(f"{fam} {prec:4s} {g:8s} p50 {p50:9.1f} ms  p95 {p95:9.1f} ms"
                      + (f"  ×{rec['ratio_to_vanilla']:.2f} vanilla" if rec["ratio_to_vanilla"] else ""), flush=True)


if __name__ == "__main__":
    main()
