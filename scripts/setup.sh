#!/usr/bin/env bash
# Set up artpose on a fresh Debian machine as root: system libraries for Open3D, a virtual
# environment in .venv, the CPU build of torch and the package with its test extras.
# Quick when already done (a stamp records what was installed).
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
for lib in libgl1 libegl1 libusb-1.0-0 libgomp1; do
  dpkg -s "$lib" >/dev/null 2>&1 || need_apt+=("$lib")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing system libraries ${need_apt[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq && apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv

stamp=.venv/.artpose-setup
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing torch (CPU build) and artpose into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  # the CPU build first: a later 'torch' requirement is then already satisfied
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[test]"
  echo "$want" > "$stamp"
fi

# refuse a CUDA build of torch (several GB, useless here)
.venv/bin/python - <<'PYEOF'
import sys, importlib.metadata as md
import torch
cuda_pkgs = [d.metadata["Name"] for d in md.distributions() if (d.metadata["Name"] or "").lower().startswith("nvidia-")]
if torch.version.cuda is not None or cuda_pkgs:
    sys.exit(f"setup: a CUDA build of torch arrived (cuda={torch.version.cuda}, {cuda_pkgs}); expected the CPU build")
PYEOF
