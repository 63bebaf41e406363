"""Check .venv against what scripts/setup.sh installs, from package metadata alone (fast: no imports).

Exit 0: artpose and every requirement of artpose[test] are installed at versions pyproject.toml and
scripts/constraints.txt admit, torch is the CPU build, and no full Open3D build sits where
open3d-cpu is published. Exit 3: something is missing or at another version (setup installs again).
Exit 1: a build that must not be there (CUDA torch, nvidia-* wheels, the full Open3D).
"""
from __future__ import annotations

import importlib.metadata as md
import platform
import sys
from pathlib import Path

try:
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    from packaging.version import Version
except ImportError:  # a new .venv: pip's own copy
    from pip._vendor.packaging.requirements import Requirement
    from pip._vendor.packaging.utils import canonicalize_name
    from pip._vendor.packaging.version import Version

LOCK = Path(__file__).with_name("constraints.txt")


def installed() -> dict[str, str]:
    return {canonicalize_name(d.metadata["Name"] or ""): d.version for d in md.distributions()}


def locked() -> dict[str, Requirement]:
    lines = (line.split("#")[0].strip() for line in LOCK.read_text().splitlines())
    return {canonicalize_name(r.name): r for r in (Requirement(line) for line in lines if line)}


def missing(have: dict[str, str]) -> list[str]:
    if "artpose" not in have:
        return ["artpose"]
    lock = locked()
    out = []
    for text in md.requires("artpose") or []:
        req = Requirement(text)
        if req.marker is not None and not req.marker.evaluate({"extra": "test"}):
            continue
        name = canonicalize_name(req.name)
        version = have.get(name)
        if version is None:
            out.append(f"{req.name} (not installed)")
            continue
        for spec in (req.specifier, lock[name].specifier if name in lock else None):
            if spec is not None and not spec.contains(Version(version).public, prereleases=True):
                out.append(f"{req.name} {version} (wanted {spec})")
    return out


def main() -> int:
    have = installed()
    cuda = sorted(n for n in have if n.startswith("nvidia-"))
    torch_version = have.get("torch", "")
    if cuda or "+cu" in torch_version:
        print(f"setup: a CUDA build of torch arrived (torch {torch_version}, {cuda}); expected the CPU build",
              file=sys.stderr)
        return 1
    if platform.system() == "Linux" and platform.machine() == "x86_64" and "open3d" in have:
        print("setup: the full Open3D build (0.9 GB) is installed; expected open3d-cpu on Linux x86_64",
              file=sys.stderr)
        return 1
    gaps = missing(have)
    if gaps:
        print("setup: .venv lacks " + ", ".join(gaps), file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
