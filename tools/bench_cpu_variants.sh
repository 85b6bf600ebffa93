#!/usr/bin/env bash
# CPU chunk latency of the real-size GR00T-N1.5 / N1.6 / N1.7 heads: this engine and the upstream
# PyTorch heads (tools/bench_torch_variants.py, f32 and bf16) in one run, interleaved per variant as
# engine → PyTorch → engine, so that the shared machine's drifting load shows up as the spread
# between the two engine rounds instead of silently biasing one side. Within each engine round the
# guidance kinds alternate chunk by chunk (acg bench does that).
#   PYTHON=/work/pyenv-lerobot/bin/python REPS=3 VARIANTS="n1.5-3b n1.6-3b n1.7" PRECISIONS="f32 bf16" tools/bench_cpu_variants.sh
# ENGINE_ONLY=1 skips the PyTorch heads (the engine's two rounds still run back to back), for the
# ACG ÷ vanilla ratios alone on a machine without the upstream sources.
# About an hour on 2 busy cores (PyTorch's ACG chunk of N1.6 alone takes minutes). Peak memory is one
# head at a time: up to 6.9 GB (N1.7 in f32).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-/work/pyenv-lerobot/bin/python}"
REPS="${REPS:-3}"
VARIANTS="${VARIANTS:-n1.5-3b n1.6-3b n1.7}"
VL="${VL_TOKENS:-100}"
PRECISIONS="${PRECISIONS:-f32 bf16}"

echo "# $(date -u '+%F %T UTC'); $(lscpu | grep 'Model name' | sed 's/  */ /g'); $(nproc) cores; commit $(git rev-parse --short HEAD)"
echo "# vector ISA: $(grep -o -w 'avx2\|avx512f\|avx512_bf16\|amx_bf16' /proc/cpuinfo | sort -u | tr '\n' ' ')"
echo "# load average at start: $(cut -d' ' -f1-3 /proc/loadavg); MemAvailable $(grep MemAvailable /proc/meminfo | awk '{print $2/1048576 " GiB"}')"
cargo build --release -q
for v in $VARIANTS; do
  for round in 1 2; do
    for p in $PRECISIONS; do
      echo "## $v: acg (this engine), --device cpu --precision $p, round $round; load $(cut -d' ' -f1 /proc/loadavg)"
      ./target/release/acg bench --synthetic "$v" --device cpu --precision "$p" --vl-tokens "$VL" --batch 1 \
        --guidance vanilla,acg,acg-sequential --reps "$REPS" --json
    done
    if [ "$round" = 1 ] && [ "${ENGINE_ONLY:-0}" != 1 ]; then
      echo "## $v: PyTorch upstream head (tools/bench_torch_variants.py), eager, 2 threads; load $(cut -d' ' -f1 /proc/loadavg)"
      "$PY" tools/bench_torch_variants.py --variant "$v" --dtype f32,bf16 --vl-tokens "$VL" --batch 1 \
        --reps "$REPS" --threads 2 --json 2>/dev/null
    fi
  done
done
echo "# done $(date -u '+%F %T UTC'); load average $(cut -d' ' -f1-3 /proc/loadavg)"
