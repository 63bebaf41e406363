"""The URDF reader never crashes on mutated files: it loads them or raises ModelError.

ARTPOSE_FUZZ_EXAMPLES sets the budget (small by default; raise it for a longer on-demand run).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from artpose.errors import ModelError
from artpose.geometry import is_rigid
from artpose.urdf import load_model

EXAMPLES = int(os.environ.get("ARTPOSE_FUZZ_EXAMPLES", "60"))

TOKENS = ["nan", "inf", "-1e400", "", "0 0 0", "1 2", "abc", "revolute", "prismatic", "spherical",
          "link_0", "base", "textured_objs/none.obj", "package://x/y.obj", "-3.2", "1e-12", "<", "\"", "&"]


def mutate(text: str, data) -> str:
    n_edits = data.draw(st.integers(1, 4))
    for _ in range(n_edits):
        kind = data.draw(st.sampled_from(["delete", "insert", "attr", "swap"]))
        if kind == "delete" and len(text) > 10:
            i = data.draw(st.integers(0, len(text) - 2))
            j = data.draw(st.integers(i + 1, min(len(text), i + 40)))
            text = text[:i] + text[j:]
        elif kind == "insert":
            i = data.draw(st.integers(0, len(text)))
            text = text[:i] + data.draw(st.sampled_from(TOKENS)) + text[i:]
        elif kind == "attr":
            quotes = [k for k, c in enumerate(text) if c == '"']
            if len(quotes) >= 2:
                k = data.draw(st.integers(0, len(quotes) // 2 - 1)) * 2
                a, b = quotes[k], quotes[k + 1]
                text = text[: a + 1] + data.draw(st.sampled_from(TOKENS)) + text[b:]
        else:
            lines = text.splitlines()
            if len(lines) > 2:
                i = data.draw(st.integers(0, len(lines) - 1))
                j = data.draw(st.integers(0, len(lines) - 1))
                lines[i], lines[j] = lines[j], lines[i]
                text = "\n".join(lines)
    return text


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_urdf_loads_or_raises_model_error(quirks_dir: Path, data):
    original = (quirks_dir / "mobility.urdf").read_text()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "partnet_quirks"
        shutil.copytree(quirks_dir, folder)
        (folder / "mobility.urdf").write_text(mutate(original, data))
        try:
            model = load_model(folder)
        except ModelError as exc:
            assert str(exc), "ModelError without a message"
            return
        # whatever loads must be a usable model
        q = model.sample_configuration(np.random.default_rng(0))
        for pose in model.forward_kinematics(q).values():
            assert is_rigid(pose, tol=1e-6)
        assert np.isfinite(model.diagonal)
