"""Read PartNet-Mobility folders and URDF files into an :class:`ArticulatedObject`.

Handles the format as it is found in the wild: several visuals per link with their own origins and
scales, ``package://`` and relative mesh paths, helper links with no geometry, joints listed before
links, continuous joints without limits, limits without effort/velocity, fixed root joints with rpy
(R = Rz Ry Rx), and OBJ files whose MTL or textures are missing. Collision elements are ignored.
"""
from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import numpy as np

from artpose.errors import ModelError
from artpose.geometry import make_pose, rpy_to_matrix
from artpose.model import ArticulatedObject, Joint, JointType, Link, Mesh

__all__ = ["load_model", "load_urdf", "read_mesh", "resolve_urdf_path"]

log = logging.getLogger(__name__)


def resolve_urdf_path(path: str | Path) -> Path:
    """A .urdf file as given, or the ``mobility.urdf`` of a PartNet-Mobility folder."""
    path = Path(path)
    if path.is_dir():
        candidate = path / "mobility.urdf"
        if not candidate.is_file():
            urdfs = sorted(path.glob("*.urdf"))
            if len(urdfs) != 1:
                raise ModelError(f"{path}: expected a folder with mobility.urdf (or one .urdf file)")
            candidate = urdfs[0]
        return candidate
    if not path.is_file():
        raise ModelError(f"{path}: expected a .urdf file or a PartNet-Mobility folder, found nothing")
    return path


def load_model(path: str | Path) -> ArticulatedObject:
    """Load a .urdf file or a PartNet-Mobility folder (its mobility.urdf)."""
    return load_urdf(resolve_urdf_path(path))


def _floats(text: str | None, count: int, what: str, default: tuple[float, ...]) -> np.ndarray:
    if text is None:
        return np.array(default, dtype=float)
    try:
        values = np.array([float(v) for v in text.split()], dtype=float)
    except ValueError:
        raise ModelError(f"{what}: expected {count} numbers, got {text!r}") from None
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise ModelError(f"{what}: expected {count} finite numbers, got {text!r}")
    return values


def _float(text: str | None, what: str) -> float | None:
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        raise ModelError(f"{what}: expected a number, got {text!r}") from None
    if not np.isfinite(value):
        raise ModelError(f"{what}: expected a finite number, got {text!r}")
    return value


def _origin(element: ET.Element | None, what: str) -> np.ndarray:
    """parent_T_child of an <origin xyz rpy> element (identity when absent)."""
    if element is None:
        return np.eye(4)
    xyz = _floats(element.get("xyz"), 3, f"{what} origin xyz", (0.0, 0.0, 0.0))
    rpy = _floats(element.get("rpy"), 3, f"{what} origin rpy", (0.0, 0.0, 0.0))
    return make_pose(rpy_to_matrix(rpy), xyz)


def _resolve_mesh_path(filename: str, urdf_dir: Path) -> Path:
    candidates = []
    if filename.startswith("package://"):
        rest = filename[len("package://"):]
        package, _, inner = rest.partition("/")
        candidates += [urdf_dir / inner, urdf_dir.parent / package / inner, urdf_dir / rest]
    elif filename.startswith("file://"):
        candidates.append(Path(filename[len("file://"):]))
    else:
        candidates.append(urdf_dir / filename)
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ModelError(f"mesh {filename!r}: expected a file, looked at {[str(c) for c in candidates]}")


@lru_cache(maxsize=256)
def _read_mesh_cached(path: str, mtime: float) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        loaded = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise ModelError(f"mesh {path}: expected a readable triangle mesh ({exc})") from None
    vertices = np.asarray(loaded.vertices, dtype=float)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if len(faces) == 0 or len(vertices) == 0:
        raise ModelError(f"mesh {path}: expected at least one triangle, the mesh is empty")
    if not np.all(np.isfinite(vertices)):
        raise ModelError(f"mesh {path}: expected finite vertex coordinates")
    faces = _consistent_winding(vertices, faces, path)
    vertices.flags.writeable = False
    faces.flags.writeable = False
    return vertices, faces


def _consistent_winding(vertices: np.ndarray, faces: np.ndarray, path: str) -> np.ndarray:
    """``faces`` with every connected piece wound one way, and a closed piece's normals outwards
    (trimesh's fix_winding and fix_inversion on a vertex-merged copy; only the flipped faces are
    reversed, so a mesh wound well already is returned as it is). Mesh files of real objects mix
    windings, and the child solvers take a face's normal for the side a camera can see."""
    import trimesh

    if len(faces) > 200_000:  # the repair walks every face; leave very large meshes as they are
        return faces
    original = trimesh.Trimesh(vertices, faces, process=False)
    repaired = original.copy()
    repaired.merge_vertices()
    trimesh.repair.fix_winding(repaired)
    trimesh.repair.fix_inversion(repaired, multibody=True)
    flip = np.einsum("fi,fi->f", original.face_normals, repaired.face_normals) < 0
    if not flip.any():
        return faces
    log.info("mesh %s: %d of %d faces rewound to match their neighbours", path, int(flip.sum()), len(faces))
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces


def read_mesh(path: str | Path) -> Mesh:
    """Vertices and faces of a mesh file (OBJ, STL, PLY ...); materials are not needed."""
    path = Path(path)
    vertices, faces = _read_mesh_cached(str(path.resolve()), path.stat().st_mtime)
    return Mesh(vertices, faces)


def _parse_link(element: ET.Element, urdf_dir: Path) -> Link:
    name = element.get("name")
    if not name:
        raise ModelError("link: expected a name attribute")
    meshes = []
    for visual in element.findall("visual"):
        link_T_visual = _origin(visual.find("origin"), f"link {name!r} visual")
        geometry = visual.find("geometry")
        mesh_el = geometry.find("mesh") if geometry is not None else None
        if mesh_el is None:
            log.debug("link %s: visual without a mesh (primitive shapes are skipped)", name)
            continue
        filename = mesh_el.get("filename")
        if not filename:
            raise ModelError(f"link {name!r}: expected a mesh filename")
        scale = _floats(mesh_el.get("scale"), 3, f"link {name!r} mesh scale", (1.0, 1.0, 1.0))
        mesh = read_mesh(_resolve_mesh_path(filename, urdf_dir))
        meshes.append(Mesh(mesh.vertices * scale, mesh.faces).transformed(link_T_visual))
    return Link(name, Mesh.concatenate(meshes))


def _parse_joint(element: ET.Element) -> Joint:
    name = element.get("name")
    if not name:
        raise ModelError("joint: expected a name attribute")
    type_text = element.get("type")
    try:
        joint_type = JointType(type_text)
    except ValueError:
        raise ModelError(
            f"joint {name!r}: expected type revolute, continuous, prismatic or fixed, got {type_text!r}"
        ) from None
    if element.find("mimic") is not None and joint_type is not JointType.FIXED:
        raise ModelError(f"joint {name!r}: <mimic> (a joint driven by another) is not supported; expected "
                         "independent movable joints (PartNet-Mobility's are)")
    parent, child = element.find("parent"), element.find("child")
    if parent is None or child is None or not parent.get("link") or not child.get("link"):
        raise ModelError(f"joint {name!r}: expected <parent link=...> and <child link=...>")
    axis = _floats(element.find("axis").get("xyz") if element.find("axis") is not None else None,
                   3, f"joint {name!r} axis", (1.0, 0.0, 0.0))
    norm = np.linalg.norm(axis)
    if joint_type is not JointType.FIXED and norm < 1e-9:
        raise ModelError(f"joint {name!r}: expected a non-zero axis, got {axis.tolist()}")
    axis = axis / norm if norm > 0 else axis
    lower = upper = None
    limit = element.find("limit")
    if limit is not None and joint_type is not JointType.CONTINUOUS:
        lower = _float(limit.get("lower"), f"joint {name!r} limit lower")
        upper = _float(limit.get("upper"), f"joint {name!r} limit upper")
        if lower is None and upper is not None:
            lower = 0.0
        if upper is None and lower is not None:
            upper = 0.0
        if lower is not None and upper is not None and lower > upper:
            raise ModelError(f"joint {name!r}: expected limit lower <= upper, got {lower} > {upper}")
    if joint_type in (JointType.REVOLUTE, JointType.PRISMATIC) and lower is None:
        raise ModelError(f"joint {name!r}: expected a <limit lower upper> for a {joint_type.value} joint")
    return Joint(name, joint_type, parent.get("link"), child.get("link"),
                 _origin(element.find("origin"), f"joint {name!r}"), axis, lower, upper)


def load_urdf(path: str | Path) -> ArticulatedObject:
    """Parse one URDF file; mesh paths resolve relative to its folder."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ModelError(f"{path}: expected well-formed URDF XML ({exc})") from None
    except OSError as exc:
        raise ModelError(f"{path}: expected a readable URDF file ({exc.strerror})") from None
    if root.tag != "robot":
        raise ModelError(f"{path}: expected a <robot> root element, got <{root.tag}>")
    links = [_parse_link(el, path.parent) for el in root.findall("link")]
    joints = [_parse_joint(el) for el in root.findall("joint")]
    if not links:
        raise ModelError(f"{path}: expected at least one <link>")
    category = ""
    semantics = path.parent / "semantics.txt"
    meta = path.parent / "meta.json"
    if meta.is_file():
        import json

        try:
            category = str(json.loads(meta.read_text()).get("model_cat", ""))
        except (ValueError, AttributeError):
            category = ""
    model = ArticulatedObject(root.get("name") or path.parent.name, links, joints, category=category)
    model.source_path = path
    model.semantics = _read_semantics(semantics) if semantics.is_file() else {}
    if all(p.mesh.is_empty for p in model.parts):
        raise ModelError(f"{path}: expected at least one link with a mesh, found none")
    return model


def _read_semantics(path: Path) -> dict[str, tuple[str, str]]:
    """semantics.txt: 'link_name joint_kind label' per line -> {link: (kind, label)}."""
    out = {}
    for line in path.read_text().splitlines():
        fields = line.split()
        if len(fields) >= 3:
            out[fields[0]] = (fields[1], " ".join(fields[2:]))
    return out
