#!/usr/bin/env bash
# Set up (see setup.sh) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# the suite writes about 30 MB of temporary files; where setup found this disk too full and put
# .venv on another one, they go there too
tmp=${TMPDIR:-/tmp}
if [ -L .venv ] && [ "$(df -Pm "$tmp" | awk 'NR == 2 {print $4}')" -lt 500 ]; then
  export TMPDIR="$(cd .venv && pwd -P)-tmp"
  mkdir -p "$TMPDIR"
fi
exec .venv/bin/python -m pytest "$@"
