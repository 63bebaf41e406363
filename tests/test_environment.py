"""The install must stay CPU-only: a CUDA build of torch is several GB and useless here."""
from __future__ import annotations

import importlib.metadata as md

import torch


def test_torch_is_cpu_build():
    assert torch.version.cuda is None, f"CUDA torch build installed ({torch.__version__})"
    nvidia = [d.metadata["Name"] for d in md.distributions() if (d.metadata["Name"] or "").lower().startswith("nvidia-")]
    assert not nvidia, f"CUDA runtime packages installed: {nvidia}"


def test_cli_help_lists_commands():
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "artpose.cli", "--help"], capture_output=True, text=True, check=True)
    assert "methods" in out.stdout and "data" in out.stdout


def _check_env():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "scripts" / "check_env.py"
    spec = importlib.util.spec_from_file_location("check_env", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_setup_check_accepts_this_environment_and_the_lock_pins_every_requirement():
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    check_env = _check_env()
    assert check_env.main() == 0
    lock = check_env.locked()
    wanted = [Requirement(t) for t in md.requires("artpose")]
    wanted = [r for r in wanted if r.marker is None or r.marker.evaluate({"extra": "test"})]
    assert wanted and all(canonicalize_name(r.name) in lock for r in wanted), sorted(set(r.name for r in wanted) - set(lock))
    assert str(lock["torch"].specifier) == "==2.13.0"


def test_setup_check_names_what_is_missing_or_off_the_lock():
    check_env = _check_env()
    have = check_env.installed()
    assert check_env.missing(have) == []
    numpy = dict(have, numpy="1.0.0")
    assert any(g.startswith("numpy 1.0.0") for g in check_env.missing(numpy))
    scipy_gone = {k: v for k, v in have.items() if k != "scipy"}
    assert check_env.missing(scipy_gone) == ["scipy (not installed)"]
    assert check_env.missing({}) == ["artpose"]


def test_setup_check_refuses_cuda_torch_and_the_full_open3d(monkeypatch):
    import platform
    check_env = _check_env()
    have = check_env.installed()
    monkeypatch.setattr(check_env, "installed", lambda: dict(have, torch="2.13.0+cu128"))
    assert check_env.main() == 1
    monkeypatch.setattr(check_env, "installed", lambda: dict(have, **{"nvidia-cublas-cu12": "12.8"}))
    assert check_env.main() == 1
    if platform.system() == "Linux" and platform.machine() == "x86_64":
        monkeypatch.setattr(check_env, "installed", lambda: dict(have, open3d="0.20.0"))
        assert check_env.main() == 1
