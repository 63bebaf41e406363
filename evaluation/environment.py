"""What a run's numbers were made with: the versions of the numerical libraries and the CPU.

The same code and data give different figures for some methods on another CPU or library version:
FPFH features differ in their last bits, a feature-space nearest neighbour flips, and RANSAC returns
another hypothesis. A run folder keeps this record (``environment.json``) and an accepted baseline
carries the one it was made in, so `artpose regress` can say when the two differ.
"""
from __future__ import annotations

import importlib.metadata as md
import json
import logging
import platform
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from artpose.observation import atomic_write_text

__all__ = ["ENVIRONMENT_FILE", "NUMERIC_PACKAGES", "describe", "differences", "record_environment",
           "read_environment"]

log = logging.getLogger(__name__)

ENVIRONMENT_FILE = "environment.json"
NUMERIC_PACKAGES = ("numpy", "scipy", "open3d", "open3d-cpu", "gtsam", "kiss-icp", "torch", "trimesh",
                    "gymnasium", "mapbox-earcut")
# the instruction-set extensions numerical kernels dispatch on
_SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "amx_tile")


def _cpu() -> dict[str, Any]:
    model, flags = platform.processor() or "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    return {"machine": platform.machine(), "model": model, "simd": [f for f in _SIMD_FLAGS if f in flags]}


def describe() -> dict[str, Any]:
    """This process's environment: Python, OS, CPU (model, SIMD extensions) and the versions of the
    numerical packages that are installed."""
    packages = {}
    for name in NUMERIC_PACKAGES:
        try:
            packages[name] = md.version(name)
        except md.PackageNotFoundError:
            continue
    return {"python": platform.python_version(), "system": f"{platform.system()} {platform.release()}",
            "cpu": _cpu(), "packages": packages}


def differences(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> list[str]:
    """What differs between two records of :func:`describe` that bears on the numbers (package
    versions, CPU model and SIMD extensions, Python), as 'what: a -> b'; [] when either is unknown."""
    if not a or not b:
        return []
    out = []
    pa, pb = a.get("packages", {}), b.get("packages", {})
    for name in sorted(set(pa) | set(pb)):
        if pa.get(name) != pb.get(name):
            out.append(f"{name}: {pa.get(name, 'absent')} -> {pb.get(name, 'absent')}")
    ca, cb = a.get("cpu", {}), b.get("cpu", {})
    for key in ("machine", "model", "simd"):
        if ca.get(key) != cb.get(key):
            va, vb = ca.get(key), cb.get(key)
            if key == "simd":
                va, vb = " ".join(va or []) or "none", " ".join(vb or []) or "none"
            out.append(f"cpu {key}: {va} -> {vb}")
    if a.get("python") != b.get("python"):
        out.append(f"python: {a.get('python')} -> {b.get('python')}")
    return out


def read_environment(run_dir: str | Path) -> dict[str, Any] | None:
    """A run folder's environment record, or None when it has none (runs made before it existed)."""
    path = Path(run_dir) / ENVIRONMENT_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def record_environment(run_dir: str | Path) -> list[str]:
    """Write this process's environment to ``run_dir/environment.json``; when the folder holds a
    record of another environment (a run resumed elsewhere), keep the first one, log the
    differences as a warning and return them."""
    current = describe()
    earlier = read_environment(run_dir)
    if earlier is None:
        atomic_write_text(Path(run_dir) / ENVIRONMENT_FILE, json.dumps(current, indent=1, sort_keys=True))
        return []
    changed = differences(earlier, current)
    if changed:
        log.warning("%s: resumed in another environment than its first records were made in (%s); its figures "
                    "mix the two", run_dir, "; ".join(changed))
    return changed


if __name__ == "__main__":  # pragma: no cover
    json.dump(describe(), sys.stdout, indent=1)
