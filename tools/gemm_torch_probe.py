#!/usr/bin/env python3
"""PyTorch's side of examples/gemm_probe.rs and examples/bf16_probe.rs: `y = x @ W.T` for the
engine's linear shapes, in f32 and bf16, with the weights streamed from DRAM (cycled through
copies of at least --cold-mb per dtype, as the probes do), 2 threads by default.

    /work/pyenv/bin/python tools/gemm_torch_probe.py [--reps 30] [--m 50,100] \
        [--shapes 720x4096,1024x8192,...] [--dtype f32,bf16] [--threads 2] [--cold-mb 640]

This is what a PyTorch user's head runs for each nn.Linear (torch.nn.functional.linear: oneDNN /
MKL sgemm in f32; in bf16 oneDNN's AMX kernels on AMX CPUs, else its AVX512-BF16 or widening
paths). Printed per cell: median ms (best), GFLOP/s, GB/s of weights.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--m", default="50,100")
    ap.add_argument("--shapes", default="1536x1536,1536x3072,1536x6144,6144x1536")
    ap.add_argument("--dtype", default="f32,bf16")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cold-mb", type=float, default=640.0)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    ms = [int(m) for m in a.m.split(",")]
    shapes = [tuple(int(v) for v in s.split("x")) for s in a.shapes.split(",")]
    dtypes = {"f32": torch.float32, "bf16": torch.bfloat16}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {a.reps} samples per cell,"
          f" median (best); weights cold ({a.cold_mb:.0f} MB cycled per dtype)")
    print(f"{'m':>4} {'k':>5} {'n':>5} {'dtype':>5} | {'ms med (best)':>17} {'GFLOP/s':>8} {'GB/s':>6}")
    for k, n in shapes:
        for dn in a.dtype.split(","):
            dt = dtypes[dn]
            esize = 4 if dt == torch.float32 else 2
            copies = max(2, int(a.cold_mb * 1e6 // (n * k * esize)) + 1)
            g = torch.Generator().manual_seed(0)
            w0 = (torch.rand(n, k, generator=g) - 0.5).to(dt)
            ws = [w0.clone() for _ in range(copies)]
            for m in ms:
                x = (torch.rand(m, k, generator=g) - 0.5).to(dt)
                with torch.inference_mode():
                    torch.nn.functional.linear(x, ws[0])  # warm-up
                    ts = []
                    for r in range(a.reps):
                        w = ws[r % copies]
                        t = time.perf_counter()
                        torch.nn.functional.linear(x, w)
                        ts.append(time.perf_counter() - t)
                med, best = statistics.median(ts), min(ts)
                print(f"{m:>4} {k:>5} {n:>5} {dn:>5} | {med * 1e3:>8.3f} ({best * 1e3:>6.3f}) "
                      f"{2 * m * n * k / med / 1e9:>8.1f} {n * k * esize / med / 1e9:>6.1f}", flush=True)
            del ws


if __name__ == "__main__":
    main()
