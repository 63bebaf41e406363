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
# PyTorch's own index of CPU-only wheels
TORCH_INDEX=${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
command -v "$PY" >/dev/null 2>&1 || PY=python3
# a full install ends at 2.0 GB in .venv (torch 0.75 GB of it) and peaked at 2.2 GB while pip
# unpacked (measured on a fresh machine); no pip cache is written, so nothing is stored twice
need_mb=2400
if [ ! -x .venv/bin/python ]; then
  # a link left dangling (its RAM disk was cleared by a reboot) or a venv made half
  if [ -L .venv ]; then rm .venv; else rm -rf .venv; fi
  home=$(bash scripts/venv_home.sh "$need_mb")
  if [ "$home" = . ]; then
    "$PY" -m venv .venv
  else
    # this disk is too full: the venv goes where there is room and .venv links to it
    venv="$home/artpose-venv-$(pwd -P | sha256sum | cut -c1-12)"
    echo "setup: too little free disk here for .venv; it goes in $venv (setup makes it again if that is cleared)" >&2
    rm -rf "$venv"
    "$PY" -m venv "$venv"
    ln -s "$venv" .venv
  fi
fi

stamp=.venv/.artpose-setup
want=$(cat pyproject.toml scripts/constraints.txt scripts/setup.sh | sha256sum | cut -d' ' -f1)
env_rc=0
.venv/bin/python scripts/check_env.py 2>/dev/null || env_rc=$?
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ] || [ "$env_rc" -ne 0 ]; then
  if compgen -G ".venv/lib/python*/site-packages/torch" >/dev/null; then need_mb=700; fi
  free_mb=$(df -Pm .venv/ | awk 'NR == 2 {print $4}')
  if [ "${free_mb:-0}" -lt "$need_mb" ]; then
    echo "setup: only ${free_mb} MB free on $(df -P .venv/ | awk 'NR == 2 {print $6}'); installing artpose's environment needs about ${need_mb} MB (remove .venv to let setup place it where there is room)" >&2
    exit 1
  fi
  export PIP_NO_CACHE_DIR=1
  # pip unpacks on the disk that holds .venv, the one just checked
  export TMPDIR="$PWD/.venv/.pip-tmp"
  rm -rf "$TMPDIR" && mkdir -p "$TMPDIR"
  echo "setup: installing torch (CPU build) and artpose into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  # the CPU build first, so the 'torch' requirement below is already satisfied. PyPI's torch is the
  # CUDA build on Linux x86_64 (several GB of nvidia-* wheels); the CPU build comes from PyTorch's CPU
  # wheel index, pinned there to its +cpu version so that an index out of reach is an error, not a
  # CUDA download. One page is asked for (--no-deps: torch's dependencies come with artpose below),
  # so where that host is unreachable and pip's own sources hold the wheel the index costs ~0 s.
  torch_req="torch==2.13.0"
  if [ "$(uname -s)-$(uname -m)" = Linux-x86_64 ]; then torch_req="torch==2.13.0+cpu"; fi
  .venv/bin/python -m pip install -q --no-deps --extra-index-url "$TORCH_INDEX" --retries 2 --timeout 30 "$torch_req"
  # an older .venv may hold the full Open3D build, which shares the module with open3d-cpu
  if [ "$(uname -s)-$(uname -m)" = Linux-x86_64 ] && .venv/bin/python -m pip show -q open3d >/dev/null 2>&1; then
    .venv/bin/python -m pip uninstall -y -q open3d
  fi
  # the versions the accepted benchmark baseline was made with (see scripts/constraints.txt)
  .venv/bin/python -m pip install -q -c scripts/constraints.txt -e ".[test]"
  rm -rf "$TMPDIR" && unset TMPDIR
  echo "$want" > "$stamp"
fi

# what arrived: refuses a CUDA build of torch (several GB, useless here) and, where the CPU-only
# Open3D is published, the full one (0.9 GB); checks every requirement is installed
.venv/bin/python scripts/check_env.py
