"""A run folder's files: the lock that keeps a second run out, ``results.jsonl`` (one JSON record
per line, read back with a torn last line dropped, appended to as records arrive, rewritten
sorted) and ``run.json`` (the settings a resume must share)."""
from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from artpose.errors import ConfigError, DataError, OutputError
from artpose.observation import atomic_write_text

__all__ = ["Appender", "LOCK_FILE", "RESULTS_FILE", "RUN_FILE", "RunLock", "check_run_settings", "keyed_records",
           "read_records", "record_key", "write_records"]

log = logging.getLogger(__name__)

RESULTS_FILE = "results.jsonl"
RUN_FILE = "run.json"
LOCK_FILE = ".lock"


class RunLock:
    """``DIR/.lock`` created with O_EXCL holding our pid; a lock whose pid is gone is stale and taken over."""

    def __init__(self, out_dir: Path):
        self.path = Path(out_dir) / LOCK_FILE

    def __enter__(self) -> "RunLock":
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                pid = self._holder()
                if pid is not None and _alive(pid):
                    raise OutputError(f"{self.path.parent}: expected a run folder no other run is writing; "
                                      f"process {pid} holds {self.path}") from None
                log.warning("removing stale lock %s (pid %s is gone)", self.path, pid)
                self.path.unlink(missing_ok=True)
                continue
            except OSError as exc:
                raise OutputError(f"{self.path.parent}: expected a writable run folder ({exc.strerror})") from None
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return self
        raise OutputError(f"{self.path}: could not take the run lock")

    def _holder(self) -> int | None:
        try:
            return int(self.path.read_text().strip() or "0") or None
        except (OSError, ValueError):
            return None

    def __exit__(self, *exc: object) -> None:
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def read_records(path: str | Path, repair: bool = False) -> list[dict[str, Any]]:
    """Records of a results.jsonl; a torn last line (a run killed mid-write) is dropped, and with
    ``repair`` cut off the file so appends start on a clean line."""
    path = Path(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        log.warning("%s: dropping a torn last line (%d bytes)", path, len(data) - end)
        if repair:
            with open(path, "r+b") as f:
                f.truncate(end)
    records = []
    for number, line in enumerate(data[:end].decode("utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            log.warning("%s:%d: skipping a line that is not JSON", path, number)
    return records


def record_key(rec: Mapping[str, Any]) -> tuple[str, str, str, str]:
    # the split too: cases of two splits may share ids (in a split folder made by hand)
    return (rec["method"], rec["protocol"], rec["case"], str(rec.get("split", "")))


_RECORD_KEYS = ("method", "protocol", "case", "status")


def keyed_records(path: Path, records: Iterable[Any]) -> dict[tuple[str, str, str, str], dict[str, Any]]:
    """``records`` of the results file ``path`` by (method, protocol, case, split); a record that is not
    an object with those keys and a status raises DataError."""
    keyed = {}
    for rec in records:
        missing = [k for k in _RECORD_KEYS if k not in rec] if isinstance(rec, dict) else list(_RECORD_KEYS)
        if missing:
            raise DataError(f"{path}: expected records that are JSON objects with keys {', '.join(_RECORD_KEYS)}; "
                            f"one lacks {', '.join(missing)}: {json.dumps(rec)[:120]} (fix or delete the file, "
                            "or use --fresh)")
        keyed[record_key(rec)] = rec
    return keyed


def check_run_settings(out_dir: Path, config: dict[str, Any], added: Sequence[str] = ()) -> None:
    """Write ``config`` (the settings a run's records depend on) to ``out_dir/run.json``, or, when
    the folder holds an earlier run, raise ConfigError if any of them differs (a resume must not
    mix records made under other settings). A setting named in ``added`` that the earlier run
    lacks (its records do not depend on it) is added to its run.json instead."""
    path = out_dir / RUN_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: expected the JSON run settings of an earlier run ({exc}); fix or delete it, "
                            "or use --fresh") from None
        if not isinstance(old, dict):
            raise DataError(f"{path}: expected the run settings as a JSON object, got {type(old).__name__}; "
                            "fix or delete it, or use --fresh")
        for key in config:
            if old.get(key) != config.get(key) and not (key in added and key not in old):
                raise ConfigError(f"{out_dir}: holds a run with {key}={old.get(key)!r}, this one has "
                                  f"{config.get(key)!r}; expected the same settings to resume (use another --out)")
        new = {key: config[key] for key in added if key in config and key not in old}
        if new:
            atomic_write_text(path, json.dumps({**old, **new}, indent=1, sort_keys=True))
    else:
        atomic_write_text(path, json.dumps(config, indent=1, sort_keys=True))


class Appender:
    """Appends one JSON line per record: flushed at once (a killed run loses nothing), fsynced at
    most every ``sync_s`` seconds and on close (a power cut loses at most that much)."""

    def __init__(self, path: Path, sync_s: float = 1.0):
        self.file = open(path, "a", encoding="utf-8")
        self.sync_s = sync_s
        self.last_sync = time.monotonic()

    def write(self, record: Mapping[str, Any]) -> None:
        self.file.write(json.dumps(record, sort_keys=True) + "\n")
        self.file.flush()
        if time.monotonic() - self.last_sync >= self.sync_s:
            os.fsync(self.file.fileno())
            self.last_sync = time.monotonic()

    def close(self) -> None:
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()


def write_records(path: Path, records: Iterable[Mapping[str, Any]]) -> None:
    """Replace the results file ``path`` by ``records``, one sorted-key JSON line each (atomically)."""
    atomic_write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
