"""Write a procedural object as a PartNet-Mobility folder: mobility.urdf, textured_objs/*.obj,
semantics.txt and meta.json.

Category builders describe an object in the *builder frame* (the base frame of the written URDF:
z up, +x the object's front) at the zero joint state. The writer lays it out the way PartNet-Mobility
does: a geometry-less ``base`` root link; the body as the last link ``link_N``, fixed to ``base``
with rpy ``(pi/2, 0, -pi/2)`` so the meshes live in PartNet's shared y-up object frame; every
moving part ``link_i`` (joint ``joint_i``) has its frame on its joint axis and visual origins that
undo the joint origins. Floats are written with fixed precision, so the same spec gives the same bytes.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from artpose.errors import OutputError
from artpose.geometry import rpy_to_matrix
from artpose.model import Mesh

__all__ = ["JointSpec", "PartSpec", "ObjectSpec", "write_instance", "ROOT_RPY", "FORMAT_VERSION"]

FORMAT_VERSION = 1
ROOT_RPY_TEXT = "1.570796326794897 0 -1.570796326794897"
ROOT_RPY = np.array([float(v) for v in ROOT_RPY_TEXT.split()])
base_R_object = rpy_to_matrix(ROOT_RPY)
_SEMANTIC_KIND = {"revolute": "hinge", "continuous": "hinge", "prismatic": "slider"}


@dataclass(frozen=True)
class JointSpec:
    """A movable joint in the builder frame: ``point`` (3,) on the axis, unit ``axis`` (3,), limits
    in radians (revolute) or metres (prismatic); None limits for continuous joints."""

    type: str
    point: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float | None = None
    upper: float | None = None


@dataclass
class PartSpec:
    """One rigid part: a semantic ``label`` and named visuals (builder frame, zero joint state).
    ``joint`` moves it relative to part ``parent`` (an index into ObjectSpec.children, -1 = body)."""

    label: str
    visuals: list[tuple[str, Mesh]]
    joint: JointSpec | None = None
    parent: int = -1


@dataclass
class ObjectSpec:
    category: str
    body: PartSpec
    children: list[PartSpec]
    dimensions_m: dict[str, float] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)


def _num(value: float) -> str:
    return f"{round(float(value), 6) + 0.0:.6f}"  # + 0.0 turns -0.0 into 0.0


def _vec(values) -> str:
    return " ".join(_num(v) for v in values)


def _obj_text(mesh_object: Mesh) -> str:
    vertices = np.round(mesh_object.vertices, 6) + 0.0
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a} {b} {c}" for a, b, c in mesh_object.faces + 1]
    return "\n".join(lines) + "\n"


def _to_object(points_builder: np.ndarray) -> np.ndarray:
    """Builder (= base) frame coordinates to PartNet's object frame: object = base_R_object^T base."""
    return np.asarray(points_builder, dtype=float) @ base_R_object


def _render(spec: ObjectSpec, name: str) -> tuple[str, dict[str, str], str]:
    """(URDF text, {obj file name: text}, semantics text)."""
    n = len(spec.children)
    parts = spec.children + [spec.body]
    origin_object = [_to_object(p.joint.point) if p.joint else np.zeros(3) for p in parts]
    objs: dict[str, str] = {}
    link_xml, joint_xml, semantics = [], [], []
    for index, part in enumerate(parts):
        link = f"link_{index}"
        visuals = []
        for visual_name, mesh_builder in part.visuals:
            file_name = f"original-{len(objs) + 1}.obj"
            objs[file_name] = _obj_text(Mesh(_to_object(mesh_builder.vertices), mesh_builder.faces))
            for tag in ("visual", "collision"):
                attr = f' name="{visual_name}"' if tag == "visual" else ""
                visuals.append(
                    f'\t\t<{tag}{attr}>\n\t\t\t<origin xyz="{_vec(-origin_object[index])}"/>\n'
                    f'\t\t\t<geometry>\n\t\t\t\t<mesh filename="textured_objs/{file_name}"/>\n'
                    f"\t\t\t</geometry>\n\t\t</{tag}>"
                )
        link_xml.append(f'\t<link name="{link}">\n' + "\n".join(visuals) + "\n\t</link>")
        if part.joint is None:
            semantics.append(f"{link} static {part.label}")
            joint_xml.append(
                f'\t<joint name="joint_{index}" type="fixed">\n\t\t<origin rpy="{ROOT_RPY_TEXT}" xyz="0 0 0"/>\n'
                f'\t\t<child link="{link}"/>\n\t\t<parent link="base"/>\n\t</joint>'
            )
            continue
        joint = part.joint
        parent = n if part.parent < 0 else part.parent
        axis = _to_object(np.asarray(joint.axis, dtype=float) / np.linalg.norm(joint.axis))
        limit = ""
        if joint.type != "continuous":
            limit = f'\n\t\t<limit lower="{_num(joint.lower)}" upper="{_num(joint.upper)}"/>'
        semantics.append(f"{link} {_SEMANTIC_KIND[joint.type]} {part.label}")
        joint_xml.append(
            f'\t<joint name="joint_{index}" type="{joint.type}">\n'
            f'\t\t<origin xyz="{_vec(origin_object[index] - origin_object[parent])}"/>\n'
            f'\t\t<axis xyz="{_vec(axis)}"/>\n\t\t<child link="{link}"/>\n'
            f'\t\t<parent link="link_{parent}"/>{limit}\n\t</joint>'
        )
    urdf = "\n".join(['<?xml version="1.0" ?>', f'<robot name="{name}">', '\t<link name="base"/>',
                      *link_xml, *joint_xml, "</robot>"]) + "\n"
    return urdf, objs, "\n".join(semantics) + "\n"


def write_instance(spec: ObjectSpec, seed: int, out_dir: str | Path) -> Path:
    """Write ``spec`` as a PartNet-Mobility folder at ``out_dir`` and return that path.

    The folder is assembled beside ``out_dir`` and renamed into place, so readers never see half an
    object. An existing ``out_dir`` is replaced only when it is empty or an earlier instance written
    here (its meta.json names this generator); anything else raises OutputError.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not _replaceable(out_dir):
        raise OutputError(f"{out_dir}: expected a missing or empty folder, or an instance written by "
                          "artpose.shapes, to replace; it holds other files")
    name = f"{spec.category}_{seed}"
    urdf, objs, semantics = _render(spec, name)
    meta = {"model_cat": spec.category, "seed": int(seed), "generator": "artpose.shapes",
            "format_version": FORMAT_VERSION, "up_base": [0.0, 0.0, 1.0], "front_base": [1.0, 0.0, 0.0],
            "dimensions_m": {k: round(float(v), 6) for k, v in sorted(spec.dimensions_m.items())},
            "notes": dict(sorted(spec.notes.items()))}
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.", suffix=".tmp"))
    except OSError as exc:
        raise OutputError(f"{out_dir}: expected a writable location ({exc.strerror})") from None
    try:
        (staging / "textured_objs").mkdir()
        for file_name, text in objs.items():
            (staging / "textured_objs" / file_name).write_text(text)
        (staging / "mobility.urdf").write_text(urdf)
        (staging / "semantics.txt").write_text(semantics)
        (staging / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        os.chmod(staging, 0o755)
        _move_into_place(staging, out_dir)
    except OSError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise OutputError(f"{out_dir}: could not write the object folder ({exc.strerror})") from None
    return out_dir


def _replaceable(out_dir: Path) -> bool:
    if not out_dir.is_dir():
        return False
    if not any(out_dir.iterdir()):
        return True
    try:
        return json.loads((out_dir / "meta.json").read_text()).get("generator") == "artpose.shapes"
    except (OSError, ValueError, AttributeError):
        return False


def _move_into_place(staging: Path, out_dir: Path, attempts: int = 50) -> None:
    """Rename ``staging`` to ``out_dir``; whatever is there (an older copy, possibly being replaced
    by another process at the same time) is moved aside first and removed afterwards."""
    for attempt in range(attempts):
        try:
            os.replace(staging, out_dir)  # succeeds when out_dir is missing or an empty folder
            return
        except OSError:
            if attempt == attempts - 1 or not (out_dir.exists() or out_dir.is_symlink()):
                raise
        old = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.", suffix=".old"))
        try:
            os.replace(out_dir, old / "previous")
        except FileNotFoundError:  # another writer moved it first
            pass
        finally:
            shutil.rmtree(old, ignore_errors=True)
