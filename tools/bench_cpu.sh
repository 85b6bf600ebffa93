#!/usr/bin/env bash
# CPU chunk latency at GR00T-N1-2B size: our engine in f32 and bf16, and the PyTorch head in f32 and
# bf16 (`.to(torch.bfloat16)`; oneDNN's AMX kernels on AMX CPUs), back to back on the same machine,
# so their ratios mean something. Ends with one table. About 10 minutes on a 2-core machine.
#   PYTHON=path/to/venv/bin/python [REPS=5] tools/bench_cpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-pyenv/bin/python}"
REPS="${REPS:-5}"
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT

echo "# $(date -u '+%F %T UTC'); $(lscpu | grep 'Model name' | sed 's/  */ /g'); $(nproc) cores;" \
  "commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
cargo build --release -q
for p in f32 bf16; do
  echo "## acg (this engine), --device cpu --precision $p"
  ./target/release/acg bench --synthetic n1-2b --device cpu --precision "$p" --steps 16 --vl-tokens 100 \
    --batch 1 --guidance vanilla,acg,acg-sequential --reps "$REPS" --json | tee "$OUT/acg-$p.jsonl"
done
for p in f32 bf16; do
  echo "## PyTorch head (tools/bench_torch.py --dtype $p), eager, 2 threads"
  "$PY" tools/bench_torch.py --steps 16 --vl-tokens 100 --batch 1 --reps "$REPS" --threads 2 --dtype "$p" \
    --json 2>/dev/null | tee "$OUT/torch-$p.jsonl"
done

# Weights streamed per step at N1-2B size (K/V of the VL tokens and the AdaLN tables are per chunk):
# 8 cross blocks x 10 D^2 + 8 self blocks x 12 D^2 (D = 1536) = 415.2 M, plus the action encoder's
# W2 (actions half) and W3, proj_out_2 and the decoder, 6.8 M: 422 M weights. acg-sequential and
# PyTorch's ACG read them twice. Floor: that many bytes at FLOOR_GBS (the VM's measured read rate).
"$PY" - "$OUT" "${FLOOR_GBS:-24.6}" <<'EOF'
import json, os, sys
out, floor = sys.argv[1], float(sys.argv[2])
W = 422.0e6
rows = {}
for name in ["acg-f32", "acg-bf16", "torch-f32", "torch-bf16"]:
    with open(os.path.join(out, name + ".jsonl")) as f:
        rows[name] = {r["guidance"]: r for r in (json.loads(l) for l in f if l.strip())}
anchor = rows["torch-bf16"]["vanilla"]["p50_ms"]
print()
print("| engine | weights | guidance | p50 ms/chunk | p95 | ÷ own vanilla | ÷ PyTorch bf16 vanilla |"
      " GB/s of weights | of the floor |")
print("|---|---|---|---|---|---|---|---|---|")
for name, label in [("acg-f32", "acg"), ("acg-bf16", "acg"), ("torch-f32", "PyTorch"), ("torch-bf16", "PyTorch")]:
    prec = name.split("-")[1]
    bytes_per_w = 4 if prec == "f32" else 2
    van = rows[name]["vanilla"]["p50_ms"]
    for g, r in rows[name].items():
        passes = 2 if (g == "acg-sequential" or (label == "PyTorch" and g == "acg")) else 1
        gbs = passes * W * bytes_per_w * 16 / (r["p50_ms"] / 1e3) / 1e9
        floor_ms = passes * W * bytes_per_w * 16 / (floor * 1e9) * 1e3
        print(f"| {label} | {prec} | {g} | {r['p50_ms']:.0f} | {r['p95_ms']:.0f} | {r['p50_ms'] / van:.2f} |"
              f" {r['p50_ms'] / anchor:.2f} | {gbs:.1f} | {100 * floor_ms / r['p50_ms']:.0f} % |")
print(f"\nfloor: {W / 1e6:.0f} M weights per pass per step, 16 steps, at {floor} GB/s:"
      f" {W * 2 * 16 / floor / 1e6:.0f} ms per chunk in bf16, {W * 4 * 16 / floor / 1e6:.0f} ms in f32")
EOF
