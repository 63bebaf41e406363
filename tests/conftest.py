from __future__ import annotations

import os
from pathlib import Path

import pytest

# keep numerical libraries to one thread per worker in tests: CI has 2 cores
os.environ.setdefault("OMP_NUM_THREADS", "1")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
QUIRKS = SHARED / "fixtures" / "partnet_quirks"


@pytest.fixture(scope="session")
def quirks_dir() -> Path:
    if not QUIRKS.is_dir():
        pytest.skip(f"fixture folder {QUIRKS} not present")
    return QUIRKS


@pytest.fixture(scope="session")
def quirks_model(quirks_dir):
    from artpose.urdf import load_model

    return load_model(quirks_dir)
