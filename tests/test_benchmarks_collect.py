"""The speed benchmarks in benchmarks/ collect, and stay out of the normal test run."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_benchmark_file_collects_at_least_one_test():
    files = sorted(f"benchmarks/{p.name}" for p in (ROOT / "benchmarks").glob("bench_*.py"))
    assert files, "no benchmarks/bench_*.py found"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    proc = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "benchmarks/"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-4000:]
    assert "error" not in output.lower(), output[-4000:]
    per_file: Counter[str] = Counter()
    for line in proc.stdout.splitlines():  # node ids (-q), or "file: count" lines (-qq, with the project's -q)
        found = re.fullmatch(r"(benchmarks/[^:\s]+\.py)(?:::\S.*|: (\d+))", line.strip())
        if found:
            per_file[found.group(1)] += int(found.group(2) or 1)
    assert {f: per_file[f] for f in files if per_file[f] < 1} == {}
    assert set(per_file) == set(files)  # only bench_*.py files, each once


def test_the_normal_run_leaves_benchmarks_out_and_disabled():
    options = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert options["testpaths"] == ["tests"]
    assert "--benchmark-disable" in options["addopts"].split()
