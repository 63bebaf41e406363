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
