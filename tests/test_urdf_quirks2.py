"""URDF / OBJ quirks found by an audit of the reader: OBJ whitespace and BOMs, mirroring scales,
models without surface area, side-file encodings, primitive and collision-only geometry, the ROS
package layout, non-convex polygons, COLLADA units, the mesh cache key and non-physical limits.
Every fixture is written into tmp_path."""
from __future__ import annotations

import logging
import math
import os

import numpy as np
import pytest

from artpose.errors import ModelError
from artpose.urdf import load_model, read_mesh

BOX_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
BOX_F = "f 1 2 4\nf 1 4 3\nf 5 7 8\nf 5 8 6\nf 1 5 6\nf 1 6 2\nf 3 4 8\nf 3 8 7\nf 1 3 7\nf 1 7 5\nf 2 6 8\nf 2 8 4\n"
BOX_OBJ = "".join(f"v {x:g} {y:g} {z:g}\n" for x, y, z in BOX_V) + BOX_F


def link(name, mesh="box.obj", extra="", origin=""):
    visual = f'<visual>{origin}<geometry><mesh filename="{mesh}"{extra}/></geometry></visual>' if mesh else ""
    return f'<link name="{name}">{visual}</link>'


def joint(name, parent, child, kind="revolute", extra='<limit lower="0" upper="1"/>'):
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<axis xyz="0 0 1"/>{extra}</joint>')


def write(folder, body, files=None, urdf_name="mobility.urdf"):
    folder.mkdir(parents=True, exist_ok=True)
    for rel, content in ({"box.obj": BOX_OBJ} if files is None else files).items():
        path = folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    (folder / urdf_name).write_text(f'<?xml version="1.0"?><robot name="t">{body}</robot>')
    return folder


ONE = link("a") + link("b", mesh=None) + joint("j", "a", "b")


def volume(mesh):
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    tm.merge_vertices()
    return tm.volume


# ---------------------------------------------------------------- 1. OBJ whitespace and BOM
def _third_vertex(edit):
    lines = BOX_OBJ.splitlines()
    lines[2] = edit(lines[2])
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("obj", [
    b"\xef\xbb\xbf" + BOX_OBJ.encode(),                          # a UTF-8 BOM before the first 'v'
    _third_vertex(lambda line: line.replace("v ", "v\t", 1)),     # one tab after the keyword
    _third_vertex(lambda line: "  " + line),                      # one line indented
    BOX_OBJ.replace(" ", "\t"),                                   # tabs everywhere
    "".join("\t " + line + "\n" for line in BOX_OBJ.splitlines()),  # every line indented
], ids=["bom", "tab_after_v", "leading_space", "tabs", "all_indented"])
def test_obj_whitespace_and_bom_keep_every_vertex(tmp_path, obj):
    # a loose vertex at the end (exporters keep them) keeps shifted indices in range: read as
    # trimesh reads them, these would load silently as another shape, or as an empty mesh
    obj = obj + (b"v 5 5 5\n" if isinstance(obj, bytes) else "v 5 5 5\n")
    mesh = load_model(write(tmp_path, ONE, {"box.obj": obj})).links["a"].mesh
    assert len(mesh.faces) == 12  # trimesh drops the loose vertex
    np.testing.assert_array_equal(mesh.vertices, BOX_V)
    assert mesh.triangle_areas.sum() == pytest.approx(6.0)


# ---------------------------------------------------------------- 2. mirroring scale
def test_mirroring_scale_keeps_the_faces_outward(tmp_path):
    model = load_model(write(tmp_path, link("a", extra=' scale="-1 2 1"') + link("b", mesh=None)
                             + joint("j", "a", "b")))
    mesh = model.links["a"].mesh
    np.testing.assert_allclose(mesh.vertices.min(0), [-1, 0, 0])
    np.testing.assert_allclose(mesh.vertices.max(0), [0, 2, 1])
    assert volume(mesh) == pytest.approx(2.0)            # not -2: inside out
    assert volume(model.parts[0].mesh) == pytest.approx(2.0)


# ---------------------------------------------------------------- 3. no surface area
@pytest.mark.parametrize("extra, obj, message", [
    (' scale="0 0 0"', BOX_OBJ, "non-zero"),
    (' scale="1 1 0"', BOX_OBJ, "non-zero"),
    ("", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n", "surface area"),
])
def test_models_without_surface_area_are_refused(tmp_path, extra, obj, message):
    body = link("a", extra=extra) + link("b", mesh=None) + joint("j", "a", "b")
    with pytest.raises(ModelError, match=message):
        load_model(write(tmp_path, body, {"box.obj": obj}))


# ---------------------------------------------------------------- 4. side-file encodings
def test_semantics_and_meta_with_bom_or_other_encodings(tmp_path, caplog):
    body = link("link_0") + link("base", mesh=None) + joint("j", "base", "link_0")
    sem = "link_0 hinge rotation_door\r\nbase free base\r\n"
    model = load_model(write(tmp_path / "bom", body, {"box.obj": BOX_OBJ, "semantics.txt": b"\xef\xbb\xbf" + sem.encode(),
                                                      "meta.json": b'\xef\xbb\xbf{"model_cat": "Door"}'}))
    assert model.semantics == {"link_0": ("hinge", "rotation_door"), "base": ("free", "base")}
    assert model.category == "Door"
    with caplog.at_level(logging.WARNING, logger="artpose.urdf"):
        model = load_model(write(tmp_path / "latin1", body, {"box.obj": BOX_OBJ,
                                                             "semantics.txt": "link_0 hinge porte_\xe9\n".encode("latin-1")}))
    assert model.semantics == {"link_0": ("hinge", "porte_\ufffd")}
    assert "semantics.txt" in caplog.text and "UTF-8" in caplog.text
    assert load_model(write(tmp_path / "binary", body, {"box.obj": BOX_OBJ, "semantics.txt": bytes(range(256))}))


# ---------------------------------------------------------------- 5. primitives and collision-only links
def test_primitive_visuals_are_built_in_the_link_frame(tmp_path):
    def prim(name, geometry, origin=""):
        return f'<link name="{name}"><visual>{origin}<geometry>{geometry}</geometry></visual></link>'

    body = (prim("box", '<box size="1 2 3"/>', '<origin xyz="1 0 0"/>')
            + prim("cyl", '<cylinder radius="0.5" length="2"/>', '<origin rpy="1.5707963267948966 0 0"/>')
            + prim("ball", '<sphere radius="0.3"/>')
            + joint("j1", "box", "cyl") + joint("j2", "box", "ball"))
    model = load_model(write(tmp_path, body, {}))
    box, cyl, ball = (model.links[n].mesh for n in ("box", "cyl", "ball"))
    np.testing.assert_allclose(box.vertices.min(0), [0.5, -1, -1.5])
    np.testing.assert_allclose(box.vertices.max(0), [1.5, 1, 1.5])
    assert volume(box) == pytest.approx(6.0)
    # the cylinder runs along its z; the origin turns that z onto the link's -y
    np.testing.assert_allclose(cyl.vertices.min(0), [-0.5, -1, -0.5], atol=1e-9)
    np.testing.assert_allclose(cyl.vertices.max(0), [0.5, 1, 0.5], atol=1e-9)
    assert volume(cyl) == pytest.approx(math.pi * 0.25 * 2, rel=0.02)
    np.testing.assert_allclose(np.linalg.norm(ball.vertices, axis=1), 0.3)
    assert volume(ball) == pytest.approx(4 / 3 * math.pi * 0.3 ** 3, rel=0.03)


@pytest.mark.parametrize("geometry, message", [
    ('<box size="1 0 1"/>', "box size"), ('<box/>', "box size"),
    ('<cylinder radius="0.5"/>', "cylinder length"), ('<sphere radius="-1"/>', "sphere radius"),
])
def test_bad_primitives_raise(tmp_path, geometry, message):
    body = f'<link name="a"><visual><geometry>{geometry}</geometry></visual></link>' + link("b") + joint("j", "a", "b")
    with pytest.raises(ModelError, match=message):
        load_model(write(tmp_path, body))


def test_collision_geometry_only_for_links_without_visual_geometry(tmp_path, caplog):
    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    collision = '<collision><geometry><mesh filename="tri.obj"/></geometry></collision>'
    body = (f'<link name="a">{collision}</link>'
            f'<link name="b"><visual><geometry><mesh filename="box.obj"/></geometry></visual>{collision}</link>'
            + joint("j", "a", "b"))
    with caplog.at_level(logging.INFO, logger="artpose.urdf"):
        model = load_model(write(tmp_path, body, {"box.obj": BOX_OBJ, "tri.obj": tri}))
    assert len(model.links["a"].mesh.faces) == 1      # collision-only: its collision mesh
    assert len(model.links["b"].mesh.faces) == 12     # a visual: the collision is not added
    assert "link a" in caplog.text and "collision" in caplog.text
    # a missing collision mesh leaves such a link without geometry, with a warning
    body = '<link name="a"><collision><geometry><mesh filename="gone.obj"/></geometry></collision></link>' + link("b")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="artpose.urdf"):
        model = load_model(write(tmp_path / "gone", body + joint("j", "a", "b")))
    assert model.links["a"].mesh.is_empty and "gone.obj" in caplog.text


# ---------------------------------------------------------------- 6. package:// in a ROS layout
@pytest.mark.parametrize("folder_name", ["my_pkg", "checkout_of_my_pkg"])
def test_package_uri_in_the_ros_layout(tmp_path, folder_name):
    pkg = tmp_path / folder_name
    write(pkg / "urdf", link("a", mesh="package://my_pkg/meshes/visual/box.obj") + link("b", mesh=None)
          + joint("j", "a", "b"), {}, urdf_name="robot.urdf")
    (pkg / "meshes" / "visual").mkdir(parents=True)
    (pkg / "meshes" / "visual" / "box.obj").write_text(BOX_OBJ)
    assert len(load_model(pkg / "urdf" / "robot.urdf").links["a"].mesh.faces) == 12


# ---------------------------------------------------------------- 7. non-convex polygons
L_SHAPE = [(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)]  # area 3, reflex corner at (1, 1)


def _polygon_obj(pts, order):
    return "".join(f"v {x} {y} 0\n" for x, y in pts) + "f " + " ".join(str(i + 1) for i in order) + "\n"


@pytest.mark.parametrize("pts, order, area", [
    (L_SHAPE, [2, 3, 4, 5, 0, 1], 3.0),                    # a fan from (2, 1) covers (1..2, 1..2) too
    ([(0, 0), (2, 1), (0, 2), (0.5, 1)], [0, 1, 2, 3], 1.5),  # a dart: the diagonal (0, 0)-(0, 2) is outside
    ([(0, 0), (2, 1), (0, 2), (0.5, 1)], [1, 2, 3, 0], 1.5),  # the dart from its tip: a fan is right
    (L_SHAPE, range(6), 3.0),                                # a fan from (0, 0) is right as well
])
def test_non_convex_obj_polygons_are_triangulated_inside(tmp_path, pts, order, area):
    pytest.importorskip("mapbox_earcut")
    (tmp_path / "p.obj").write_text(_polygon_obj(pts, order))
    mesh = read_mesh(tmp_path / "p.obj")
    tri = mesh.vertices[mesh.faces]
    signed = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    assert len(mesh.faces) == len(pts) - 2
    assert mesh.triangle_areas.sum() == pytest.approx(area)
    assert np.all(signed > 0)                               # the polygon's own winding (+z) kept


def test_convex_polygons_load_as_trimesh_fans_them(tmp_path):
    hexagon = [(math.cos(k * math.pi / 3), math.sin(k * math.pi / 3)) for k in range(6)]
    (tmp_path / "p.obj").write_text(_polygon_obj(hexagon, range(6)))
    mesh = read_mesh(tmp_path / "p.obj")
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])


def test_non_convex_polygon_without_earcut_is_named_in_a_warning(tmp_path, monkeypatch, caplog):
    import sys

    monkeypatch.setitem(sys.modules, "mapbox_earcut", None)  # import fails
    (tmp_path / "nc.obj").write_text(_polygon_obj(L_SHAPE, [2, 3, 4, 5, 0, 1]))
    with caplog.at_level(logging.WARNING, logger="artpose.urdf"):
        read_mesh(tmp_path / "nc.obj")
    assert "nc.obj" in caplog.text and "non-convex" in caplog.text


# ---------------------------------------------------------------- 8. COLLADA units
def test_collada_unit_is_applied(tmp_path):
    pytest.importorskip("collada")
    import re

    import trimesh

    faces = np.array([[int(i) - 1 for i in line.split()[1:]] for line in BOX_F.splitlines()])
    dae = trimesh.Trimesh(BOX_V, faces, process=False).export(file_type="dae")
    dae = dae if isinstance(dae, bytes) else dae.encode()
    dae = re.sub(rb"<unit[^>]*/>", b"", dae).replace(b"<asset>", b'<asset><unit meter="0.01" name="centimeter"/>', 1)
    (tmp_path / "m.dae").write_bytes(dae)
    mesh = read_mesh(tmp_path / "m.dae")
    np.testing.assert_allclose(mesh.vertices.max(0) - mesh.vertices.min(0), [0.01, 0.01, 0.01])


# ---------------------------------------------------------------- 9. the mesh cache key
def test_mesh_cache_sees_new_content_under_the_old_mtime(tmp_path):
    path = tmp_path / "box.obj"
    path.write_text(BOX_OBJ)
    st = os.stat(path)
    assert read_mesh(path).vertices.max() == 1
    path.write_text(BOX_OBJ.replace("v 1 1 1", "v 9 9 9"))  # same size
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))   # as cp -p / rsync -t / tar would
    assert read_mesh(path).vertices.max() == 9


# ---------------------------------------------------------------- 10. non-physical limits
@pytest.mark.parametrize("kind, limit", [
    ("revolute", '<limit lower="-1e308" upper="1e308"/>'),
    ("prismatic", '<limit lower="0" upper="1e7"/>'),
])
def test_non_physical_limits_are_refused(tmp_path, kind, limit):
    body = link("a") + link("b") + joint("j", "a", "b", kind=kind, extra=limit)
    with pytest.raises(ModelError, match="physical limits"):
        load_model(write(tmp_path, body))


@pytest.mark.parametrize("written", ["textured_objs\\box one.obj", " textured_objs/box one.obj ",
                                     "textured_objs/box%20one.obj", "package://p/textured_objs/box%20one.obj",
                                     "textured_objs/box one.obj"])
def test_mesh_names_with_backslashes_padding_or_escapes_resolve(tmp_path, written):
    """URDFs written on Windows use backslashes, URI-style names escape spaces as %20, and some pad
    the attribute with spaces: each resolves to the mesh file."""
    write(tmp_path, link("a", mesh=written) + link("b", mesh=None) + joint("j", "a", "b"),
          {"textured_objs/box one.obj": BOX_OBJ})
    assert len(load_model(tmp_path).links["a"].mesh.faces) == 12


def test_a_literal_percent_in_a_file_name_still_wins(tmp_path):
    write(tmp_path, link("a", mesh="box%20.obj") + link("b", mesh=None) + joint("j", "a", "b"),
          {"box%20.obj": BOX_OBJ, "box .obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"})
    assert len(load_model(tmp_path).links["a"].mesh.faces) == 12


def test_a_folder_with_one_upper_case_urdf_loads_and_two_are_named(tmp_path):
    write(tmp_path / "one", link("a") + link("b", mesh=None) + joint("j", "a", "b"), urdf_name="Robot.URDF")
    assert load_model(tmp_path / "one").link_names == ["a", "b"]
    write(tmp_path / "two", link("a") + link("b", mesh=None) + joint("j", "a", "b"), urdf_name="x.urdf")
    (tmp_path / "two" / "y.urdf").write_text((tmp_path / "two" / "x.urdf").read_text())
    with pytest.raises(ModelError, match="found x.urdf, y.urdf: give the file itself"):
        load_model(tmp_path / "two")
