#!/usr/bin/env bash
# The evaluations of docs/metaworld.md, from the committed models (run from the repository root,
# with `pip install ".[metaworld]"` done). EPISODES / SEEDS scale the main table (the issue's full
# table: EPISODES=30 SEEDS=3, about 90 min per model on a quiet 2-core machine); OUT is where the
# JSONL files, figures and logs go. MODEL picks one model folder (default: both, one after the other).
set -euo pipefail
EPISODES=${EPISODES:-30}
SEEDS=${SEEDS:-3}
OUT=${OUT:-docs/metaworld}
PY=${PY:-python}
mkdir -p "$OUT"
models=${MODEL:-"assets/metaworld-gr00t-n15 assets/metaworld-smolvla"}
for m in $models; do
  n=$(basename "$m")
  # 1. all tasks, chunks executed whole: vanilla, ACG (s = 3, default blocks), ACG at the scale
  #    swept on seeds 900/901, incoherent.
  $PY -m acg.metaworld eval --model "$m" --tasks all --methods vanilla,acg,acg-tuned,incoherent \
    --episodes "$EPISODES" --seeds "$SEEDS" --first-seed 0 --tune-episodes "$(( (EPISODES + 1) / 2 ))" \
    --json "$OUT/$n-main.jsonl" --plot "$OUT/$n-main.png" > "$OUT/$n-main.txt"
  # 2. the baselines on the --quick tasks
  $PY -m acg.metaworld eval --model "$m" --quick --methods vanilla,acg,ensemble,cfg,wng,smooth-action,smooth-feature \
    --json "$OUT/$n-baselines.jsonl" > "$OUT/$n-baselines.txt"
  # 3. receding horizon (8 of 16 actions executed): Self-GAD and ACG + Self-GAD
  $PY -m acg.metaworld eval --model "$m" --quick --execute 8 --methods vanilla,acg,selfgad,acg+selfgad \
    --json "$OUT/$n-receding.jsonl" > "$OUT/$n-receding.txt"
done
