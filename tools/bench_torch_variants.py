#!/usr/bin/env python3
"""Time the upstream GR00T-N1.5 / N1.6 / N1.7 action heads at real size on CPU (eager PyTorch).

    /work/pyenv-lerobot/bin/python tools/bench_torch_variants.py [--variant n1.5-3b,n1.6-3b,n1.7]
        [--dtype f32,bf16] [--guidance vanilla,acg] [--threads 2] [--vl-tokens 100] [--steps N]
        [--batch 1] [--reps 3] [--blocks B,B,..] [--scale 3] [--json] [--count-only]

The heads are the upstream modules (tools/gr00t_upstream.py) built from the released configs
(GR00T-N1.5-3B, GR00T-N1.6-3B, GR00T-N1.7-3B; table in docs/models/gr00t-variants.md), with random
weights (the fixtures' init scheme). One chunk:
  vanilla  the upstream `get_action` itself (vlln, VL self-attention, state encoder, N Euler steps),
           the initial noise injected;
  acg      the same loop with two full forward passes per step (v and v_IC with identity attention
           in --blocks, default the proposed 15,19,23 for 32 layers / 7,9,11 for 16), s = --scale:
           the reference schedule, as tools/bench_torch.py times it for N1.
N defaults to the config's num_inference_timesteps (4 for all three). The VL tokens are random
[B, S, 2048] features; for N1.6/N1.7 the first 2/3 of them are image tokens, none padded.
bf16 converts the f32 head in place (whole loop in bf16, as a bf16 checkpoint runs in PyTorch).
1 warm-up chunk + --reps timed chunks per (variant, dtype, guidance); prints median and p95 ms per
chunk and the acg/vanilla ratio. With --json, stdout carries one JSON object per line (the fields
of tools/bench_torch.py plus "variant", "dtype", "params") and the human-readable lines go to stderr.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gr00t_upstream as gu  # noqa: E402
from make_gr00t_variant_fixtures import default_acg_blocks, init_random_  # noqa: E402

# The released configs (only the keys the head reads; the rest is at the upstream defaults).
N1_5_3B = {
    "action_head_cfg": {
        "action_dim": 32, "action_horizon": 16, "add_pos_embed": True, "backbone_embedding_dim": 2048,
        "diffusion_model_cfg": {"attention_head_dim": 48, "cross_attention_dim": 2048, "dropout": 0.2,
                                "final_dropout": True, "interleave_self_attention": True,
                                "norm_type": "ada_norm", "num_attention_heads": 32, "num_layers": 16,
                                "output_dim": 1024, "positional_embeddings": None},
        "hidden_size": 1024, "input_embedding_dim": 1536, "max_action_dim": 32, "max_state_dim": 64,
        "max_seq_len": 1024, "num_inference_timesteps": 4, "num_target_vision_tokens": 32,
        "num_timestep_buckets": 1000, "use_vlln": True, "max_num_embodiments": 32,
        "vl_self_attention_cfg": {"attention_head_dim": 64, "dropout": 0.2, "final_dropout": True,
                                  "num_attention_heads": 32, "num_layers": 4, "positional_embeddings": None},
    },
}
_DIT32 = {"positional_embeddings": None, "num_layers": 32, "num_attention_heads": 32, "attention_head_dim": 48,
          "norm_type": "ada_norm", "dropout": 0.2, "final_dropout": True, "output_dim": 1024,
          "interleave_self_attention": True}
N1_6_3B = {
    "backbone_embedding_dim": 2048, "max_state_dim": 128, "max_action_dim": 128, "action_horizon": 50,
    "hidden_size": 1024, "input_embedding_dim": 1536, "add_pos_embed": True, "use_vlln": True,
    "max_seq_len": 1024, "use_alternate_vl_dit": True, "attend_text_every_n_blocks": 2,
    "diffusion_model_cfg": _DIT32, "num_inference_timesteps": 4, "num_timestep_buckets": 1000,
    "state_dropout_prob": 0.8, "max_num_embodiments": 32,
}
N1_7 = {
    "backbone_embedding_dim": 2048, "max_state_dim": 132, "max_action_dim": 132, "action_horizon": 40,
    "hidden_size": 1024, "input_embedding_dim": 1536, "add_pos_embed": True, "use_vlln": True,
    "max_seq_len": 1024, "use_alternate_vl_dit": True, "attend_text_every_n_blocks": 2,
    "diffusion_model_cfg": _DIT32,
    "vl_self_attention_cfg": {"positional_embeddings": None, "num_layers": 4, "num_attention_heads": 32,
                              "attention_head_dim": 64, "dropout": 0.2, "final_dropout": True},
    "num_inference_timesteps": 4, "num_timestep_buckets": 1000, "state_history_length": 1,
    "max_num_embodiments": 32,
}
REAL = {"n1.5-3b": ("n1.5", N1_5_3B), "n1.6-3b": ("n1.6", N1_6_3B), "n1.7": ("n1.7", N1_7)}


def build(name: str, meta: bool = False):
    variant, cfg = REAL[name]
    if meta:
        # shapes only: no memory, no init; the heads' training-time Beta(...) validates with .item(),
        # which meta tensors cannot do, so it is stubbed for the build
        up = gu.load_variant(variant)
        mod = up.fm if variant == "n1.5" else up.mod
        real_beta = mod.Beta
        mod.Beta = lambda *a, **k: None
        try:
            with torch.device("meta"):
                return variant, gu.build_head(variant, copy.deepcopy(cfg))
        finally:
            mod.Beta = real_beta
    return variant, gu.build_head(variant, copy.deepcopy(cfg))


def shape_report(name: str) -> dict:
    variant, head = build(name, meta=True)
    groups = {}
    for k, p in head.named_parameters():
        g = k.split(".")[0]
        if g == "model":
            g = "model.transformer_blocks" if k.startswith("model.transformer_blocks.") else "model (other)"
        groups[g] = groups.get(g, 0) + p.numel()
    n = sum(groups.values())
    dit = head.model
    c = head.config
    return {"variant": name, "params": n, "params_by_group": groups,
            "num_layers": len(dit.transformer_blocks), "input_embedding_dim": head.input_embedding_dim,
            "action_horizon": head.action_horizon,
            "action_dim": head.action_decoder.layer2.W.shape[2],
            "state_encoder_input": head.state_encoder.layer1.W.shape[1],
            "backbone_embedding_dim": head.vlln.weight.shape[0],
            "vl_self_attention_layers": len(getattr(getattr(head, "vl_self_attention", None), "transformer_blocks", [])),
            "future_tokens": head.future_tokens.weight.shape[0] if hasattr(head, "future_tokens") else 0,
            "num_inference_timesteps": c.num_inference_timesteps}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", default="n1.5-3b,n1.6-3b,n1.7")
    ap.add_argument("--dtype", default="f32,bf16")
    ap.add_argument("--guidance", default="vanilla,acg")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vl-tokens", type=int, default=100)
    ap.add_argument("--steps", type=int, default=None, help="default: the config's num_inference_timesteps")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--blocks", default=None, help="ACG blocks (default: the proposed default for the depth)")
    ap.add_argument("--scale", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--count-only", action="store_true", help="print parameter counts and shapes, no timing")
    args = ap.parse_args()
    log = sys.stderr if args.json else sys.stdout

    def say(*a):
        print(*a, file=log, flush=True)

    names = [x for x in args.variant.split(",") if x]
    for n in names:
        if n not in REAL:
            raise SystemExit(f"unknown variant {n!r} (one of {', '.join(REAL)})")
    if args.count_only:
        for n in names:
            print(json.dumps(shape_report(n)), flush=True)
        return

    torch.set_num_threads(args.threads)
    dtypes = [x for x in args.dtype.split(",") if x]
    guidances = [x for x in args.guidance.split(",") if x]
    for name in names:
        t0 = time.perf_counter()
        variant, head = build(name)
        init_random_(head, torch.Generator().manual_seed(args.seed))
        head.eval()
        nparam = sum(p.numel() for p in head.parameters())
        L = len(head.model.transformer_blocks)
        blocks = [int(b) for b in args.blocks.split(",")] if args.blocks else default_acg_blocks(L)
        steps = args.steps or head.num_inference_timesteps
        say(f"torch {torch.__version__}, threads {torch.get_num_threads()}, {name} head {nparam / 1e6:.1f} M params, "
            f"{L} DiT layers, built in {time.perf_counter() - t0:.1f} s; ACG blocks {blocks}")
        gen = torch.Generator().manual_seed(args.seed + 1)
        B, S = args.batch, args.vl_tokens
        vl = torch.randn(B, S, head.vlln.weight.shape[0], generator=gen)
        width = head.state_encoder.layer1.W.shape[1]
        state = torch.randn(B, width, generator=gen)
        ids = torch.arange(B, dtype=torch.int64) % head.state_encoder.layer1.W.shape[0]
        A = head.action_decoder.layer2.W.shape[2]
        noise = torch.randn(B, head.action_horizon, A, generator=gen)
        vmask = torch.ones(B, S, dtype=torch.bool) if variant != "n1.5" else None
        imask = (torch.arange(S) < (2 * S) // 3).expand(B, S).clone() if variant != "n1.5" else None
        results = {}
        for dt in dtypes:
            if dt == "bf16":
                head.to(torch.bfloat16)
            elif dt != "f32":
                raise SystemExit(f"unknown dtype {dt!r}")
            for gd in guidances:
                times = []
                for r in range(1 + args.reps):
                    t = time.perf_counter()
                    with torch.inference_mode():
                        if gd == "vanilla":
                            out = gu.upstream_get_action(head, variant, vl, state, ids, noise, steps, vmask, imask)
                        else:
                            out = gu.sample(head, variant, vl, state, ids, noise, steps, guidance=gd,
                                            scale=args.scale, blocks=blocks, vl_attention_mask=vmask,
                                            image_mask=imask)
                    ms = (time.perf_counter() - t) * 1e3
                    assert torch.isfinite(out.float()).all()
                    if r == 0:
                        say(f"  {name} {dt} {gd}: warm-up {ms:.1f} ms")
                    else:
                        times.append(ms)
                        say(f"  {name} {dt} {gd}: rep {r} {ms:.1f} ms")
                p50, p95 = float(np.median(times)), float(np.percentile(times, 95))
                results[(dt, gd)] = p50
                say(f"{name:8s} {dt:4s} {gd:8s} steps={steps} batch={B} vl_tokens={S}: median {p50:.1f} ms/chunk, "
                    f"p95 {p95:.1f} ms/chunk ({args.reps} reps)")
                if args.json:
                    print(json.dumps({"variant": name, "dtype": dt, "guidance": gd, "device": "torch-cpu",
                                      "steps": steps, "batch": B, "vl_tokens": S, "params": nparam,
                                      "p50_ms": round(p50, 3), "p95_ms": round(p95, 3)}), flush=True)
            if (dt, "vanilla") in results and (dt, "acg") in results:
                say(f"{name} {dt}: acg/vanilla ratio (median) {results[(dt, 'acg')] / results[(dt, 'vanilla')]:.3f}")
        del head


if __name__ == "__main__":
    main()
