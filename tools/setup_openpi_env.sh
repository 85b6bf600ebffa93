#!/usr/bin/env bash
# The Python environment for LeRobot 0.4.4's π0 / π0.5 (tools/make_vla_fixtures.py --family pi0|pi05,
# tools/bench_torch_vla.py --family pi0|pi05, tests/python/).
#
# LeRobot 0.4.4's modeling_pi0.py / modeling_pi05.py need the transformers that openpi patches
# (adaRMS GemmaRMSNorm(x, cond) -> (y, gate), modeling_gemma._gated_residual, GemmaModel.forward
# (adarms_cond=...), a cached-prefix attention that does not grow the cache when use_cache=False,
# and transformers.models.siglip.check). LeRobot's docs install it from a transformers git branch;
# openpi documents the same thing as: `pip install transformers==4.53.2` and copy
# src/openpi/models_pytorch/transformers_replace/* over the installed package. This script does the
# latter in a separate venv that reuses /work/pyenv-lerobot's packages (torch etc.) through a .pth file.
#
#   tools/setup_openpi_env.sh [OPENPI_CHECKOUT]      (default: clone github.com/Physical-Intelligence/openpi)
set -euo pipefail
BASE=${BASE:-/work/pyenv-lerobot}
VENV=${VENV:-/work/pyenv-openpi}
OPENPI=${1:-}
if [[ -z "$OPENPI" ]]; then
  OPENPI=$(mktemp -d)/openpi
  git clone --depth 1 https://github.com/Physical-Intelligence/openpi.git "$OPENPI"
fi
REPL="$OPENPI/src/openpi/models_pytorch/transformers_replace"
[[ -d "$REPL" ]] || { echo "no $REPL" >&2; exit 1; }
"$BASE/bin/python" -m venv "$VENV"
SP=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
BSP=$("$BASE/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$BSP" > "$SP/zz_base_env.pth"      # torch, safetensors, ... from the base venv (after our own)
"$VENV/bin/pip" install -q --no-deps "transformers==4.53.2" "tokenizers>=0.21,<0.22"
TP=$("$VENV/bin/python" -c 'import os, transformers; print(os.path.dirname(transformers.__file__))')
cp -r "$REPL"/* "$TP"/
"$VENV/bin/python" -c '
from transformers.models.siglip import check
assert check.check_whether_transformers_replace_is_installed_correctly()
import inspect
from transformers.models.gemma.modeling_gemma import GemmaRMSNorm
assert "cond" in inspect.signature(GemmaRMSNorm.forward).parameters
print("patched transformers OK")'
