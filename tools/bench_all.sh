#!/usr/bin/env bash
# The whole CPU table of BENCHMARKS.md: every head, f32 and bf16, this engine and the upstream PyTorch
# head in turn (engine, PyTorch, engine) so that the shared machine's drift shows up as the spread of
# the two engine rounds, then one markdown table of the targets (issue 20):
#   our ACG chunk ÷ PyTorch's *vanilla* chunk (same precision) and our ACG ÷ our vanilla.
#
#   HEADS="n1-2b n1.5-3b n1.6-3b n1.7 smolvla pi0 pi05" PRECISIONS="f32 bf16" REPS=3 TORCH_REPS=2 \
#     tools/bench_all.sh | tee bench_all.txt
#   tools/bench_all.sh --table bench_all.txt     # the table again from a saved output
#
# PyTorch per head: n1-2b tools/bench_torch.py (GR00T-N1's head, /work/pyenv: torch 2.15);
# n1.5-3b / n1.6-3b / n1.7 tools/bench_torch_variants.py (upstream heads; needs the Isaac-GR00T
# sources, ACG_ISAAC_GR00T); smolvla tools/bench_torch_vla.py (/work/pyenv-lerobot); pi0 / pi05 the
# same with openpi's transformers (/work/pyenv-openpi, tools/setup_openpi_env.sh). A PyTorch run that
# fails (a missing venv or upstream source) is reported as such in the table, never guessed.
# Engine: `acg bench --synthetic H --guidance vanilla,acg` at each head's defaults (N1: 16 steps,
# 100 VL tokens; N1.5–N1.7: 4 steps, 100 tokens; experts: 10 steps, their real prefix lengths).
# A full run takes well over an hour on 2 cores (PyTorch's f32 ACG chunks of the 3B heads alone take
# tens of seconds each): run a subset with HEADS / PRECISIONS, and say which.
set -euo pipefail
cd "$(dirname "$0")/.."

table() {
  python3 - "$1" <<'EOF'
import json, statistics, sys
eng, torch, fails = {}, {}, []
for line in open(sys.argv[1]):
    line = line.strip()
    if line.startswith("#FAIL"):
        fails.append(line[6:])
        continue
    if not line.startswith("{"):
        continue
    r = json.loads(line)
    if "tag" not in r:
        continue
    head, prec = r["tag"].split("/")
    if r.get("engine") == "torch":
        torch.setdefault((head, prec), {})[r["guidance"]] = r["p50_ms"]
    else:
        eng.setdefault((head, prec), {}).setdefault(r["guidance"], []).append(r)
keys = sorted(set(eng) | set(torch), key=lambda k: (k[0], k[1]))
print("| head | precision | our vanilla ms | our ACG ms | ACG ÷ our vanilla | PyTorch vanilla ms | PyTorch ACG ms"
      " | our ACG ÷ PyTorch vanilla | our vanilla ÷ PyTorch vanilla | targets (≤ 0.7, ≤ 1.25) |")
print("|---|---|---|---|---|---|---|---|---|---|")
for k in keys:
    e, t = eng.get(k, {}), torch.get(k, {})
    van = [r["p50_ms"] for r in e.get("vanilla", [])]
    acg = [r["p50_ms"] for r in e.get("acg", [])]
    rat = [r["ratio_to_vanilla"] for r in e.get("acg", []) if r.get("ratio_to_vanilla") is not None]
    fmt = lambda v: " / ".join(f"{x:.0f}" for x in v) if v else "—"
    tv, ta = t.get("vanilla"), t.get("acg")
    ours_vs = [a / tv for a in acg] if tv else []
    van_vs = [a / tv for a in van] if tv else []
    ok1 = "met" if ours_vs and max(ours_vs) <= 0.7 else ("missed" if ours_vs else "no PyTorch figure")
    ok2 = "met" if rat and max(rat) <= 1.25 else ("missed" if rat else "—")
    print(f"| {k[0]} | {k[1]} | {fmt(van)} | {fmt(acg)} | {' / '.join(f'{x:.2f}' for x in rat) or '—'} |"
          f" {tv and f'{tv:.0f}' or '—'} | {ta and f'{ta:.0f}' or '—'} |"
          f" {' / '.join(f'{x:.2f}' for x in ours_vs) or '—'} | {' / '.join(f'{x:.2f}' for x in van_vs) or '—'} |"
          f" {ok1}, {ok2} |")
if fails:
    print()
    for f in fails:
        print(f"- PyTorch not measured: {f}")
EOF
}

if [ "${1:-}" = "--table" ]; then
  table "$2"
  exit 0
fi

HEADS="${HEADS:-n1-2b n1.5-3b n1.6-3b n1.7 smolvla pi0 pi05}"
PRECISIONS="${PRECISIONS:-f32 bf16}"
REPS="${REPS:-3}"
TORCH_REPS="${TORCH_REPS:-2}"
PYENV="${PYENV:-/work/pyenv/bin/python}"
LEROBOT_PY="${LEROBOT_PY:-/work/pyenv-lerobot/bin/python}"
OPENPI_PY="${OPENPI_PY:-/work/pyenv-openpi/bin/python}"
ACG="${ACG:-./target/release/acg}"
OUT="$(mktemp)"
trap 'rm -f "$OUT"' EXIT

echo "# $(date -u '+%F %T UTC'); $(lscpu | grep 'Model name' | sed 's/  */ /g'); $(nproc) cores;" \
  "commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')" | tee -a "$OUT"
echo "# vector ISA: $(grep -o -w 'avx2\|avx512f\|avx512_bf16\|amx_bf16' /proc/cpuinfo | sort -u | tr '\n' ' ')" | tee -a "$OUT"
[ -x "$ACG" ] || cargo build --release -q

# Tags every JSON line with head/precision so that the table can be rebuilt from the output alone.
tag() { python3 -c '
import json, sys
tag, engine = sys.argv[1], sys.argv[2]
for line in sys.stdin:
    s = line.strip()
    if s.startswith("{"):
        r = json.loads(s); r["tag"] = tag; r["engine"] = engine; print(json.dumps(r), flush=True)
    elif s:
        print("# " + s, flush=True)
' "$1" "$2"; }

engine() { # head precision round
  echo "## acg $1 --precision $2, round $3; load $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$OUT"
  "$ACG" bench --synthetic "$1" --device cpu --precision "$2" --guidance vanilla,acg --reps "$REPS" --json \
    | tag "$1/$2" acg | tee -a "$OUT"
}

torch_run() { # head precision
  local h=$1 p=$2 py cmd
  case "$h" in
    n1-2b) py=$PYENV; cmd=(tools/bench_torch.py --steps 16 --vl-tokens 100 --batch 1 --reps "$TORCH_REPS"
             --threads 2 --dtype "$p" --json) ;;
    n1.5-3b|n1.6-3b|n1.7) py=$LEROBOT_PY; cmd=(tools/bench_torch_variants.py --variant "$h" --dtype "$p"
             --vl-tokens 100 --batch 1 --reps "$TORCH_REPS" --threads 2 --json) ;;
    smolvla) py=$LEROBOT_PY; cmd=(tools/bench_torch_vla.py --family smolvla --precision "$p" --reps "$TORCH_REPS" --json) ;;
    pi0|pi05) py=$OPENPI_PY; cmd=(tools/bench_torch_vla.py --family "$h" --precision "$p" --reps "$TORCH_REPS" --json) ;;
    *) echo "unknown head $h" >&2; exit 2 ;;
  esac
  echo "## PyTorch $h $p ($py ${cmd[*]}); load $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$OUT"
  if [ ! -x "$py" ]; then
    echo "#FAIL $h $p: no $py" | tee -a "$OUT"
    return
  fi
  local log
  log="$(mktemp)"
  if "$py" "${cmd[@]}" 2>"$log" | tag "$h/$p" torch | tee -a "$OUT"; then :; fi
  if ! grep -q "\"tag\": \"$h/$p\", \"engine\": \"torch\"" "$OUT"; then
    echo "#FAIL $h $p: $(tail -n 1 "$log")" | tee -a "$OUT"
  fi
  rm -f "$log"
}

for h in $HEADS; do
  for p in $PRECISIONS; do
    engine "$h" "$p" 1
    torch_run "$h" "$p"
    engine "$h" "$p" 2
  done
done
echo "# done $(date -u '+%F %T UTC')" | tee -a "$OUT"
echo
table "$OUT"
