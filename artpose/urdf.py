"""Read PartNet-Mobility folders and URDF files into an :class:`ArticulatedObject`.

Handles the format as it is found in the wild: several visuals per link with their own origins and
scales, ``package://`` and relative mesh paths, helper links with no geometry, joints listed before
links, continuous joints without limits, limits without effort/velocity, fixed root joints with rpy
(R = Rz Ry Rx), OBJ files whose MTL or textures are missing, OBJ text with a BOM, tabs or indented
lines, non-convex OBJ polygons, COLLADA units, mirroring scales, and <box>/<cylinder>/<sphere>
visuals. Collision elements give the geometry only of a link that has no visual geometry.
"""
from __future__ import annotations

import io
import logging
import re
import xml.etree.ElementTree as ET
from functools import lru_cache
from pathlib import Path

import numpy as np

from artpose.errors import ModelError
from artpose.geometry import make_pose, rpy_to_matrix
from artpose.model import ArticulatedObject, Joint, JointType, Link, Mesh

__all__ = ["load_model", "load_urdf", "read_mesh", "resolve_mesh_path", "resolve_urdf_path"]

log = logging.getLogger(__name__)


def resolve_urdf_path(path: str | Path) -> Path:
    """A .urdf file as given, or the ``mobility.urdf`` of a PartNet-Mobility folder."""
    path = Path(path)
    if path.is_dir():
        candidate = path / "mobility.urdf"
        if not candidate.is_file():
            urdfs = sorted(p for p in path.iterdir() if p.suffix.lower() == ".urdf" and p.is_file())
            if len(urdfs) != 1:
                found = f"found {', '.join(p.name for p in urdfs)}: give the file itself" if urdfs else "found none"
                raise ModelError(f"{path}: expected a folder with mobility.urdf (or one .urdf file), {found}")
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


def resolve_mesh_path(filename: str, urdf_dir: Path) -> Path:
    """The mesh file a URDF names: relative to the URDF's folder, ``package://`` (also in the ROS layout)
    or ``file://``; names padded with spaces, written with Windows backslashes or percent-escaped (as
    URIs are) are tried in their plain form too, after the name as written."""
    from urllib.parse import unquote

    written = filename
    plain = filename.strip().replace("\\", "/")
    candidates: list[Path] = []
    for name in dict.fromkeys([written, plain, unquote(plain)]):
        candidates += [c for c in _mesh_candidates(name, urdf_dir) if c not in candidates]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ModelError(f"mesh {filename!r}: expected a file, looked at {[str(c) for c in candidates]}")


def _mesh_candidates(filename: str, urdf_dir: Path) -> list[Path]:
    candidates = []
    if filename.startswith("package://"):
        rest = filename[len("package://"):]
        package, _, inner = rest.partition("/")
        candidates += [urdf_dir / inner, urdf_dir.parent / package / inner, urdf_dir / rest,
                       # ROS: the package folder holds urdf/ (its name may differ from the package's)
                       urdf_dir.parent / inner, urdf_dir.parent.parent / rest]
    elif filename.startswith("file://"):
        candidates.append(Path(filename[len("file://"):]))
    else:
        candidates.append(urdf_dir / filename)
    return candidates


_BOM = b"\xef\xbb\xbf"
_OBJ_VERTEX = re.compile(rb"\nv +(\S+) +(\S+) +(\S+)")
_OBJ_POLYGON = re.compile(rb"\nf +\S+ +\S+ +\S+ +\S[^\n]*")  # a face line of four or more vertices


def _obj_clean_text(raw: bytes) -> bytes:
    """OBJ text with the whitespace the OBJ format allows but trimesh's reader skips a line over
    made plain: a UTF-8 BOM before the first line, tabs as separators, indented lines. trimesh drops
    such a line, so every later vertex index shifts by one (a different shape, or an empty mesh).
    Returns ``raw`` itself when nothing needs changing."""
    needs = raw.startswith(_BOM) or b"\t" in raw or raw[:1].isspace() or re.search(rb"\n[ \v\f]", raw)
    if not needs:
        return raw
    text = raw[len(_BOM):] if raw.startswith(_BOM) else raw
    # continuation lines are joined first (as trimesh does), so their indent stays a separator
    text = text.replace(b"\r\n", b"\n").replace(b"\\\n", b"").replace(b"\t", b" ")
    return b"\n".join(line.lstrip() for line in text.split(b"\n"))


def _polygons_in_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For polygons (m, k, 3): whether each is convex (m,), and their 2D coordinates (m, k, 2) in
    their planes, counter-clockwise about their Newell normals. A polygon without area counts as
    convex (a fan is as good as anything)."""
    points = points - points.mean(axis=1, keepdims=True)
    normal = np.cross(points, np.roll(points, -1, axis=1)).sum(axis=1)
    norm = np.linalg.norm(normal, axis=1)
    degenerate = norm <= 1e-12 * np.maximum(np.abs(points).max(axis=(1, 2)), 1e-150) ** 2
    normal = normal / np.where(degenerate, 1.0, norm)[:, None]
    helper = np.where((np.abs(normal[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    u = np.cross(normal, helper)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    w = np.cross(normal, u)
    flat = np.stack([np.einsum("mkj,mj->mk", points, u), np.einsum("mkj,mj->mk", points, w)], axis=2)
    edges = np.roll(flat, -1, axis=1) - flat
    prev = np.roll(edges, 1, axis=1)
    turn = prev[..., 0] * edges[..., 1] - prev[..., 1] * edges[..., 0]
    lengths = np.linalg.norm(edges, axis=2) * np.linalg.norm(prev, axis=2)
    winding = np.arctan2(turn, np.einsum("mkj,mkj->mk", prev, edges)).sum(axis=1)
    # every corner turns left (or goes straight) and the boundary goes round once: not a star
    convex = np.all(turn >= -1e-9 * lengths, axis=1) & (np.abs(winding) < 2 * np.pi + 1e-6)
    return convex | degenerate, flat


def _obj_triangulate_polygons(text: bytes, path: str) -> bytes | None:
    """Face lines of more than three vertices that are not convex, split into triangles by ear
    clipping (mapbox_earcut) in the polygon's plane, each keeping the polygon's winding; trimesh fans
    every polygon from its first vertex, which covers area outside a non-convex one. Convex polygons
    are left to trimesh. Without mapbox_earcut the non-convex polygons are named in a warning. None when
    no line changes."""
    text = b"\n" + text  # every line, the first too, starts after a newline
    found = _OBJ_POLYGON.findall(text)
    if not found:
        return None
    joined = b"".join(found)
    if b"/" in joined:  # keep the vertex index of each 'v/vt/vn'
        joined = re.sub(rb"/[^ \n]*", b"", joined)
    rows = [line.split()[1:] for line in joined.split(b"\n")[1:]]
    before = np.zeros(len(rows), dtype=np.int64)  # vertices defined before each polygon line
    if b"-" in joined:  # negative indices count back from the vertices defined so far
        vertex_starts = np.array([m.start() for m in _OBJ_VERTEX.finditer(text)], dtype=np.int64)
        before = np.searchsorted(vertex_starts, [m.start() for m in _OBJ_POLYGON.finditer(text)])
    lengths = np.fromiter(map(len, rows), dtype=np.int64, count=len(rows))
    non_convex = []
    try:
        vertices = np.array(_OBJ_VERTEX.findall(text), dtype=float).reshape(-1, 3)
        for count in np.unique(lengths):
            which = np.flatnonzero(lengths == count)
            index = np.array([rows[i] for i in which], dtype=np.int64)
            index = np.where(index > 0, index - 1, before[which, None] + index)
            if index.min() < 0 or index.max() >= len(vertices):
                return None
            convex, flat = _polygons_in_plane(vertices[index])
            non_convex += [(int(which[g]), flat[g]) for g in np.flatnonzero(~convex)]
    except ValueError:
        return None  # not what it looks like: let trimesh read (or refuse) it as it is
    if not non_convex:
        return None
    try:
        import mapbox_earcut
    except ImportError:
        log.warning("mesh %s: %d non-convex polygon(s) fanned from their first vertex, which covers area outside "
                    "them (expected triangles or convex polygons; triangulating them needs mapbox_earcut)",
                    path, len(non_convex))
        return None
    spans = [m.span() for m in _OBJ_POLYGON.finditer(text)]
    pieces, end, unfixed = [], 0, 0
    for row, flat in sorted(non_convex, key=lambda item: item[0]):
        start, stop = spans[row]
        tokens = text[start:stop].split()[1:]
        triangles = mapbox_earcut.triangulate_float64(flat, np.array([len(flat)], dtype=np.uint32)).reshape(-1, 3)
        if len(triangles) != len(flat) - 2:  # self-intersecting: earcut gives up on part of it
            unfixed += 1
            continue
        a, b, c = flat[triangles[:, 0]], flat[triangles[:, 1]], flat[triangles[:, 2]]
        clockwise = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) < 0
        triangles[clockwise] = triangles[clockwise][:, ::-1]  # the polygon's own winding
        pieces += [text[end:start], b"".join(b"\nf " + b" ".join(tokens[i] for i in tri) for tri in triangles)]
        end = stop
    if unfixed:
        log.warning("mesh %s: %d self-intersecting polygon(s) fanned from their first vertex (expected simple "
                    "polygons)", path, unfixed)
    if unfixed == len(non_convex):
        return None
    log.info("mesh %s: %d non-convex polygon(s) triangulated by ear clipping", path, len(non_convex) - unfixed)
    return b"".join(pieces + [text[end:]])[1:]


def _load_trimesh(path: str):
    """trimesh's mesh of a file; OBJ text is cleaned first (:func:`_obj_clean_text`, non-convex
    polygons :func:`_obj_triangulate_polygons`), a COLLADA file's <unit> applied (metres)."""
    import trimesh

    options = dict(force="mesh", process=False, skip_materials=True)
    suffix = Path(path).suffix.lower()
    if suffix != ".obj":
        if suffix == ".dae":
            try:
                import collada  # noqa: F401  (trimesh's COLLADA reader)
            except ImportError:
                raise ModelError(f'mesh {path}: reading COLLADA (.dae) meshes needs pycollada: '
                                 f'pip install "artpose[collada]"') from None
        loaded = trimesh.load(path, **options)
        if suffix == ".dae":
            loaded = _in_metres(loaded, path)
        return loaded
    raw = Path(path).read_bytes()
    text = _obj_clean_text(raw)
    loaded = trimesh.load(path, **options) if text is raw else trimesh.load(io.BytesIO(text), file_type="obj", **options)
    # a polygon of n vertices gives n - 2 triangles: more triangles than face lines means polygons
    face_lines = (b"\n" + text).count(b"\nf ")
    if len(getattr(loaded, "faces", ())) > face_lines:
        polygons = _obj_triangulate_polygons(text, path)
        if polygons is not None:
            loaded = trimesh.load(io.BytesIO(polygons), file_type="obj", **options)
    return loaded


def _in_metres(loaded, path: str):
    """A COLLADA mesh scaled by its file's <unit meter=...> (trimesh reads it but leaves the
    coordinates in the file's unit)."""
    import trimesh

    units = getattr(loaded, "units", None)
    if not units:
        return loaded  # COLLADA's default unit is the metre
    try:
        factor = float(trimesh.units.unit_conversion(units, "meters"))
    except Exception:  # trimesh raises several types on a unit it cannot parse
        raise ModelError(f"mesh {path}: expected a COLLADA <unit> trimesh can convert to metres, got {units!r}") from None
    if not (np.isfinite(factor) and factor > 0):
        raise ModelError(f"mesh {path}: expected a positive COLLADA unit, got {units!r}")
    if factor != 1.0:
        log.debug("mesh %s: COLLADA unit %s, coordinates scaled by %g to metres", path, units, factor)
        loaded.vertices = np.asarray(loaded.vertices, dtype=float) * factor
    return loaded


@lru_cache(maxsize=256)
def _read_mesh_cached(path: str, mtime_ns: int, ctime_ns: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        loaded = _load_trimesh(path)
    except ModelError:
        raise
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
    # the key sees a rewrite inside one mtime tick and new content under a restored mtime (cp -p,
    # rsync -t, tar): utime and every write move ctime
    st = path.stat()
    vertices, faces = _read_mesh_cached(str(path.resolve()), st.st_mtime_ns, st.st_ctime_ns, st.st_size)
    return Mesh(vertices, faces)


def _positive(element: ET.Element, attribute: str, what: str) -> float:
    value = _float(element.get(attribute), what)
    if value is None or value <= 0:
        raise ModelError(f"{what}: expected a positive number, got {element.get(attribute)!r}")
    return value


def _primitive(geometry: ET.Element, name: str, what: str) -> Mesh | None:
    """A <box size>, <cylinder radius length> (along z) or <sphere radius> centred on the visual
    frame, outward wound; None when the geometry holds none of them."""
    import trimesh

    if (box := geometry.find("box")) is not None:
        text = box.get("size")
        size = _floats(text, 3, f"link {name!r} {what} box size", (0.0, 0.0, 0.0))
        if text is None or not np.all(size > 0):
            raise ModelError(f"link {name!r} {what} box size: expected 3 positive numbers (full extents), got {text!r}")
        shape = trimesh.creation.box(extents=size)
    elif (cylinder := geometry.find("cylinder")) is not None:
        shape = trimesh.creation.cylinder(radius=_positive(cylinder, "radius", f"link {name!r} {what} cylinder radius"),
                                          height=_positive(cylinder, "length", f"link {name!r} {what} cylinder length"),
                                          sections=32)
    elif (sphere := geometry.find("sphere")) is not None:
        shape = trimesh.creation.icosphere(subdivisions=3,
                                           radius=_positive(sphere, "radius", f"link {name!r} {what} sphere radius"))
    else:
        return None
    return Mesh(np.asarray(shape.vertices, dtype=float), np.asarray(shape.faces, dtype=np.int64))


def _element_mesh(element: ET.Element, name: str, what: str, urdf_dir: Path) -> Mesh | None:
    """The geometry of one <visual> or <collision> in the link frame (None if it has none)."""
    link_T_element = _origin(element.find("origin"), f"link {name!r} {what}")
    geometry = element.find("geometry")
    if geometry is None:
        log.debug("link %s: %s without <geometry>, skipped", name, what)
        return None
    mesh_el = geometry.find("mesh")
    if mesh_el is None:
        mesh = _primitive(geometry, name, what)
        if mesh is None:
            log.warning("link %s: %s geometry %s is not supported (expected mesh, box, cylinder or sphere), skipped",
                        name, what, [child.tag for child in geometry])
            return None
        return mesh.transformed(link_T_element)
    filename = mesh_el.get("filename")
    if not filename:
        raise ModelError(f"link {name!r}: expected a mesh filename")
    scale_text = mesh_el.get("scale")
    scale = _floats(scale_text, 3, f"link {name!r} mesh scale", (1.0, 1.0, 1.0))
    if np.any(scale == 0):
        raise ModelError(f"link {name!r} mesh scale: expected 3 finite non-zero numbers, got {scale_text!r}")
    mesh = read_mesh(resolve_mesh_path(filename, urdf_dir))
    faces = mesh.faces
    if np.linalg.det(link_T_element[:3, :3] * scale) < 0:
        faces = faces[:, ::-1]  # a mirroring scale turns the surface inside out: wind it back outwards
    return Mesh(mesh.vertices * scale, faces).transformed(link_T_element)


def _parse_link(element: ET.Element, urdf_dir: Path) -> Link:
    name = element.get("name")
    if not name:
        raise ModelError("link: expected a name attribute")
    meshes = [m for el in element.findall("visual") if (m := _element_mesh(el, name, "visual", urdf_dir)) is not None]
    if not meshes and element.find("collision") is not None:
        try:
            meshes = [m for el in element.findall("collision")
                      if (m := _element_mesh(el, name, "collision", urdf_dir)) is not None]
        except ModelError as exc:  # a stand-in only: without it the link is as before, without geometry
            log.warning("link %s: no visual geometry, and its collision geometry is unusable (%s)", name, exc)
            meshes = []
        if meshes:
            log.info("link %s: no visual geometry, its collision geometry is used", name)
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
            # PartNet-Mobility releases give some limits as (upper, lower): the range is the same
            log.warning("joint %r: limit lower=%g > upper=%g; read as [%g, %g]", name, lower, upper, upper, lower)
            lower, upper = upper, lower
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
            category = str(json.loads(_side_text(meta)).get("model_cat", ""))
        except (ValueError, AttributeError):
            category = ""
    model = ArticulatedObject(root.get("name") or path.parent.name, links, joints, category=category)
    model.source_path = path
    model.semantics = _read_semantics(semantics) if semantics.is_file() else {}
    if all(p.mesh.is_empty for p in model.parts):
        raise ModelError(f"{path}: expected at least one link with a mesh, found none")
    area = sum(float(p.mesh.triangle_areas.sum()) for p in model.parts if not p.mesh.is_empty)
    if not area > 0:  # nothing to sample or register against; estimates would copy their start
        raise ModelError(f"{path}: expected at least one link with surface area, every triangle is degenerate")
    return model


def _side_text(path: Path) -> str:
    """A side file's text: UTF-8 with or without a BOM; bytes that are not UTF-8 become U+FFFD with a
    warning (side files only label the model, so a stray byte does not refuse it)."""
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        log.warning("%s: expected UTF-8 text, byte %d is not (%s); undecodable bytes replaced by U+FFFD",
                    path, exc.start, exc.reason)
        return raw.decode("utf-8-sig", errors="replace")


def _read_semantics(path: Path) -> dict[str, tuple[str, str]]:
    """semantics.txt: 'link_name joint_kind label' per line -> {link: (kind, label)}."""
    out = {}
    for line in _side_text(path).splitlines():
        fields = line.split()
        if len(fields) >= 3:
            out[fields[0]] = (fields[1], " ".join(fields[2:]))
    return out
