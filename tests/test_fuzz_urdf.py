"""The URDF reader never crashes on mutated files: it loads them or raises ModelError; and edits that
keep the file's meaning (whitespace, comments, attribute order and quotes, element order, line endings)
load the very same model from anywhere on disk.

ARTPOSE_FUZZ_EXAMPLES sets the budget (small by default; raise it for a longer on-demand run).
"""
from __future__ import annotations

import os
import re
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


# ---------------------------------------------------------------- edits that keep the file valid
_TAG_WITH_ATTRS = re.compile(r'<([\w:]+)((?:\s+[\w:]+="[^"]*"){2,})\s*(/?)>')
_ATTR = re.compile(r'([\w:]+)="([^"]*)"')


def _top_level_blocks(text: str) -> tuple[list[str], list[list[str]], list[str]]:
    """(lines up to <robot>, the children of <robot> as blocks of lines, </robot> and after)."""
    lines = text.split("\n")
    start = next(i for i, line in enumerate(lines) if line.lstrip().startswith("<robot"))
    end = max(i for i, line in enumerate(lines) if line.lstrip().startswith("</robot>"))
    blocks: list[list[str]] = []
    for line in lines[start + 1:end]:
        if line.startswith("\t<") and not line.startswith("\t</") or not blocks:
            blocks.append([line])
        else:
            blocks[-1].append(line)
    return lines[: start + 1], blocks, lines[end:]


def harmless_edit(text: str, data) -> str:
    """Edits that change the bytes but not the meaning of the URDF (0 to 4 of them)."""
    for _ in range(data.draw(st.integers(0, 4))):
        kind = data.draw(st.sampled_from(["space", "comment", "attr order", "quotes", "element order", "crlf"]))
        after_tags = [k + 1 for k, c in enumerate(text) if c == ">"]  # between tags, after the XML declaration
        if kind == "space":
            i = data.draw(st.sampled_from(after_tags))
            text = text[:i] + data.draw(st.sampled_from([" ", "\n", "\t\t", "  \n\n   "])) + text[i:]
        elif kind == "comment":
            i = data.draw(st.sampled_from(after_tags))
            text = text[:i] + data.draw(st.sampled_from(["<!-- x -->", "<!-- a link named \"ghost\" -->"])) + text[i:]
        elif kind == "attr order":
            tags = list(_TAG_WITH_ATTRS.finditer(text))
            m = data.draw(st.sampled_from(tags))
            attrs = _ATTR.findall(m.group(2))
            attrs = [attrs[k] for k in data.draw(st.permutations(range(len(attrs))))]
            new = f"<{m.group(1)} " + " ".join(f'{k}="{v}"' for k, v in attrs) + f"{m.group(3)}>"
            text = text[: m.start()] + new + text[m.end():]
        elif kind == "quotes":
            attrs = [m for m in _ATTR.finditer(text) if "'" not in m.group(2) and m.start() > text.index("?>")]
            m = data.draw(st.sampled_from(attrs))
            text = text[: m.start()] + f"{m.group(1)}='{m.group(2)}'" + text[m.end():]
        elif kind == "element order":
            head, blocks, tail = _top_level_blocks(text)
            blocks = [blocks[k] for k in data.draw(st.permutations(range(len(blocks))))]
            text = "\n".join(head + [line for block in blocks for line in block] + tail)
        else:
            text = text.replace("\r\n", "\n").replace("\n", "\r\n")
    return text


def _same_model(a, b) -> None:
    assert a.link_names == b.link_names and a.joint_names == b.joint_names and a.root_link == b.root_link
    assert [p.frame_link for p in a.parts] == [p.frame_link for p in b.parts]
    assert a.diagonal == b.diagonal
    q = a.sample_configuration(np.random.default_rng(0))
    fa, fb = a.forward_kinematics(q), b.forward_kinematics(q)
    assert set(fa) == set(fb) and all(np.array_equal(fa[n], fb[n]) for n in fa)


@settings(max_examples=max(1, EXAMPLES // 3), deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_meaning_preserving_edits_load_the_same_model(quirks_dir: Path, quirks_model, data):
    """A file the edits keep valid must load, wherever it lies (here: a copy in a temporary folder,
    zero edits included), and give the model the fixture gives."""
    original = (quirks_dir / "mobility.urdf").read_text()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "partnet_quirks"
        shutil.copytree(quirks_dir, folder)
        (folder / "mobility.urdf").write_bytes(harmless_edit(original, data).encode())
        _same_model(load_model(folder), quirks_model)


def test_the_fixture_copied_elsewhere_loads_the_same_model(quirks_dir: Path, quirks_model, tmp_path):
    folder = tmp_path / "partnet_quirks"
    shutil.copytree(quirks_dir, folder)
    _same_model(load_model(folder), quirks_model)
    _same_model(load_model(folder / "mobility.urdf"), quirks_model)
