#!/usr/bin/env bash
# Print the filesystem folder where a new .venv needing NEED_MB megabytes should go: "." (the
# checkout) when its disk has the room, else the first of ARTPOSE_VENV_DIRS (default: /dev/shm,
# a RAM disk, then /tmp) that has it; setup then makes .venv a link there. Exit 1, saying what is
# free where, when none has the room.
set -euo pipefail
need_mb=${1:?usage: venv_home.sh NEED_MB}

free_mb() { df -Pm "$1" 2>/dev/null | awk 'NR == 2 {print $4}'; }
mount_of() { df -P "$1" 2>/dev/null | awk 'NR == 2 {print $6}'; }

here=$(free_mb .)
if [ "${here:-0}" -ge "$need_mb" ]; then
  echo .
  exit 0
fi
seen="${here:-0} MB on $(mount_of .)"
for dir in ${ARTPOSE_VENV_DIRS:-/dev/shm /tmp}; do
  [ -d "$dir" ] && [ -w "$dir" ] || continue
  [ "$(mount_of "$dir")" = "$(mount_of .)" ] && continue
  room=$(free_mb "$dir")
  if [ "${room:-0}" -ge "$need_mb" ]; then
    echo "$dir"
    exit 0
  fi
  seen="$seen, ${room:-0} MB on $(mount_of "$dir")"
done
echo "setup: artpose's environment needs about ${need_mb} MB of free disk; free: ${seen}" >&2
exit 1
