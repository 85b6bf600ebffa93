#!/usr/bin/env python3
"""Time the PyTorch reference GR00T-N1 action head at N1-2B size on CPU (eager, f32 or bf16).

    /work/pyenv/bin/python tools/bench_torch.py [--threads 2] [--vl-tokens 100] [--steps 16]
        [--batch 1] [--reps 3] [--guidance vanilla,acg] [--dtype f32|bf16] [--json]

Random f32 weights (same init scheme as the fixtures), N1-2B shapes: D=1536 (32 heads x 48),
H=1024, A=32, T=16, max_state_dim 64, E=32, 16 layers, max_seq_len 1024 (~3.4 GB in f32).
One chunk = the full sampler (`steps` Euler steps). ACG = the reference's two full forward
passes per step (v and v_IC with identity attention in blocks 7, 9, 11), s = 3.
1 warm-up chunk + --reps timed chunks per guidance; prints median and p95 ms per chunk and
the acg/vanilla ratio. --dtype bf16 casts the head with `.to(torch.bfloat16)` and feeds bf16
inputs, as a user running a bf16 checkpoint in PyTorch would (on AMX CPUs oneDNN's
brg_matmul AMX kernels then run the linears; check with ONEDNN_VERBOSE=1). With --json, stdout
carries one JSON object per guidance per line and the human-readable summary goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gr00t_head as g  # noqa: E402
from make_fixtures import init_random_  # noqa: E402

N1_2B = dict(
    action_dim=32,
    action_horizon=16,
    hidden_size=1024,
    input_embedding_dim=1536,
    max_state_dim=64,
    max_num_embodiments=32,
    num_inference_timesteps=16,
    num_timestep_buckets=1000,
    add_pos_embed=True,
    max_seq_len=1024,
    num_layers=16,
    num_attention_heads=32,
    attention_head_dim=48,
    output_dim=1024,
    interleave_self_attention=True,
)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vl-tokens", type=int, default=100)
    ap.add_argument("--steps", type=int, default=16)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--guidance", default="vanilla,acg", help="comma list of vanilla,acg,incoherent")
    ap.add_argument("--scale", type=float, default=g.DEFAULT_ACG_SCALE)
    ap.add_argument("--blocks", default="7,9,11")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dtype", choices=["f32", "bf16"], default="f32")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    log = sys.stderr if args.json else sys.stdout

    def say(*a):
        print(*a, file=log, flush=True)

    torch.set_num_threads(args.threads)
    blocks = [int(b) for b in args.blocks.split(",") if b]
    guidances = [x for x in args.guidance.split(",") if x]

    t0 = time.perf_counter()
    cfg = g.HeadConfig(**N1_2B)
    head = g.Gr00tActionHead(cfg)
    init_random_(head, torch.Generator().manual_seed(args.seed))
    head.eval()
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[args.dtype]
    head = head.to(dtype)
    nparam = sum(p.numel() for p in head.parameters())
    say(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
        f"N1-2B head {nparam / 1e6:.1f} M params {args.dtype} "
        f"({nparam * head.param_dtype().itemsize / 1e9:.2f} GB), "
        f"built in {time.perf_counter() - t0:.1f} s")

    gen = torch.Generator().manual_seed(args.seed + 1)
    B = args.batch
    vl = torch.randn(B, args.vl_tokens, cfg.input_embedding_dim, generator=gen).to(dtype)
    state = torch.randn(B, cfg.max_state_dim, generator=gen).to(dtype)
    ids = torch.arange(B, dtype=torch.int64) % cfg.max_num_embodiments
    noise = torch.randn(B, cfg.action_horizon, cfg.action_dim, generator=gen).to(dtype)

    results = {}
    with torch.inference_mode():
        for gd in guidances:
            times = []
            for r in range(1 + args.reps):
                t = time.perf_counter()
                out = head.sample(vl, state, ids, noise, steps=args.steps, guidance=gd,
                                  scale=args.scale, blocks=blocks)
                dt = (time.perf_counter() - t) * 1e3
                assert torch.isfinite(out).all()
                if r == 0:
                    say(f"  {gd}: warm-up {dt:.1f} ms")
                else:
                    times.append(dt)
                    say(f"  {gd}: rep {r} {dt:.1f} ms")
            p50 = float(np.median(times))
            p95 = float(np.percentile(times, 95))
            results[gd] = (p50, p95)
            say(f"{gd:10s} {args.dtype} steps={args.steps} batch={B} vl_tokens={args.vl_tokens}: "
                f"median {p50:.1f} ms/chunk, p95 {p95:.1f} ms/chunk ({args.reps} reps)")
            if args.json:
                print(json.dumps({"guidance": gd, "device": "torch-cpu", "dtype": args.dtype,
                                  "steps": args.steps,
                                  "batch": B, "vl_tokens": args.vl_tokens,
                                  "p50_ms": round(p50, 3), "p95_ms": round(p95, 3)}), flush=True)
    if "vanilla" in results and "acg" in results:
        say(f"acg/vanilla ratio (median): {results['acg'][0] / results['vanilla'][0]:.3f}")


if __name__ == "__main__":
    main()
