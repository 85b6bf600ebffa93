#!/usr/bin/env bash
# CPU chunk latency of the SmolVLA / π0 / π0.5 action experts at real size: this engine
# (`acg bench --synthetic F`: random weights, the real prefix lengths 241 / 816 / 968, chunk 50,
# 10 steps, batch 1) and LeRobot's PyTorch denoise loop of the same expert
# (tools/bench_torch_vla.py, f32 and bf16), in one run on the same machine. The engine is timed
# before, between and after the PyTorch runs, so a drift of the shared machine shows up.
#   FAMILIES="smolvla pi0 pi05" REPS=5 TORCH_REPS=3 TORCH_BF16_REPS=2 PRECISIONS="f32 bf16" tools/bench_vla_cpu.sh | tee out.txt
# Needs /work/pyenv-lerobot (SmolVLA) and /work/pyenv-openpi (π0, π0.5; tools/setup_openpi_env.sh),
# or LEROBOT_PY / OPENPI_PY. JSON lines, one per (engine, precision, guidance) and timing block.
set -euo pipefail
cd "$(dirname "$0")/.."
FAMILIES="${FAMILIES:-smolvla pi0 pi05}"
REPS="${REPS:-5}"
TORCH_REPS="${TORCH_REPS:-3}"
TORCH_BF16_REPS="${TORCH_BF16_REPS:-2}"
LEROBOT_PY="${LEROBOT_PY:-/work/pyenv-lerobot/bin/python}"
OPENPI_PY="${OPENPI_PY:-/work/pyenv-openpi/bin/python}"

echo "# $(date -u '+%F %T UTC'); $(lscpu | grep 'Model name' | sed 's/  */ /g'); $(nproc) cores; commit $(git rev-parse --short HEAD)"
cargo build --release -q
PRECISIONS="${PRECISIONS:-f32 bf16}"
acg() {
  for p in $PRECISIONS; do
    echo "## acg $1 --precision $p (block $2), load $(cut -d' ' -f1-3 /proc/loadavg)"
    ./target/release/acg bench --synthetic "$1" --device cpu --precision "$p" --guidance vanilla,acg,acg-sequential \
      --reps "$REPS" --json
  done
}
for fam in $FAMILIES; do
  py="$OPENPI_PY"; [ "$fam" = smolvla ] && py="$LEROBOT_PY"
  acg "$fam" 1
  echo "## PyTorch $fam f32, load $(cut -d' ' -f1-3 /proc/loadavg)"
  "$py" tools/bench_torch_vla.py --family "$fam" --precision f32 --reps "$TORCH_REPS" --json 2>/dev/null
  acg "$fam" 2
  echo "## PyTorch $fam bf16, load $(cut -d' ' -f1-3 /proc/loadavg)"
  "$py" tools/bench_torch_vla.py --family "$fam" --precision bf16 --reps "$TORCH_BF16_REPS" --json 2>/dev/null
  acg "$fam" 3
done
echo "# done $(date -u '+%F %T UTC')"
