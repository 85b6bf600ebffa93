#!/usr/bin/env python3
"""Multiply-adds of one GR00T-N1.5 / N1.6 / N1.7 chunk, vanilla and ACG as this engine schedules it,
counted from the released heads' shapes (src/models/gr00t/config.rs: `n1_5_3b`, `n1_6_3b`,
`n1_7_3b`). No dependencies:

    python3 tools/acg_arithmetic.py [--vl-tokens 100] [--steps 4]

What it prints is the lower bound of ACG ÷ vanilla on a machine where every product is
arithmetic-bound (the 2-core CPUs of BENCHMARKS.md at 41–102 rows): any exact schedule computes at
least these products. Counted per row of the DiT's sequence (state, future tokens, actions):
self-attention block 12·D² (Q, K, V, O and the 4D-wide FF), cross block 10·D² (Q, O, FF), the
action encoder and decoder on the action rows; per chunk: the VL self-attention blocks (12·C² per
VL token) and every cross block's K/V (2·C·D per VL token). ACG adds, per step, the blocks from the
first perturbed one on for the incoherent stream, less Q and K in the perturbed blocks (identity
attention), plus its decoder. Attention scores, norms and the tables are left out (< 2 %).
"""

import argparse

D = 1536  # 32 heads × 48
C = 2048  # backbone_embedding_dim = cross_attention_dim
HIDDEN = 1024  # decoder width (hidden_size)

# name: (rows per stream, action rows, DiT layers, ACG blocks, VL self-attention layers, action dim)
HEADS = {
    "GR00T-N1.5-3B": (1 + 32 + 16, 16, 16, (7, 9, 11), 4, 32),
    "GR00T-N1.6-3B": (1 + 50, 50, 32, (15, 19, 23), 0, 128),
    "GR00T-N1.7-3B": (1 + 40, 40, 32, (15, 19, 23), 4, 132),
}


def block(i: int) -> int:
    """Multiply-adds per row of DiT block i (odd: self-attention, even: cross-attention)."""
    return 12 * D * D if i % 2 == 1 else 10 * D * D


def chunk(rows, t, layers, blocks, vl_layers, adim, s, steps):
    encoder = t * (adim * D + 2 * D * D)  # W1, W2's action half, W3
    decoder = t * (D * HIDDEN + HIDDEN * HIDDEN + HIDDEN * adim)  # proj_out_2, action decoder
    vanilla_step = rows * sum(block(i) for i in range(layers)) + encoder + decoder
    fork = min(blocks)
    ic_step = rows * sum(block(i) - (2 * D * D if i in blocks else 0) for i in range(fork, layers)) + decoder
    per_chunk = s * vl_layers * 12 * C * C + s * (layers // 2) * 2 * C * D
    return per_chunk + steps * vanilla_step, per_chunk + steps * (vanilla_step + ic_step), per_chunk


def positive(text: str) -> int:
    """An integer ≥ 1 (argparse turns the ValueError into one usage line)."""
    v = int(text)
    if v < 1:
        raise ValueError(text)
    return v


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vl-tokens", type=positive, default=100)
    ap.add_argument("--steps", type=positive, default=4)
    a = ap.parse_args()
    print(f"{a.vl_tokens} VL tokens, {a.steps} steps, batch 1")
    print(f"{'head':<15} {'vanilla GMAC':>13} {'ACG GMAC':>9} {'ACG ÷ vanilla':>14} {'per-chunk share':>16}")
    for name, (rows, t, layers, blocks, vl_layers, adim) in HEADS.items():
        v, g, pc = chunk(rows, t, layers, blocks, vl_layers, adim, a.vl_tokens, a.steps)
        print(f"{name:<15} {v / 1e9:>13.1f} {g / 1e9:>9.1f} {g / v:>14.3f} {pc / v:>16.2f}")


if __name__ == "__main__":
    main()
