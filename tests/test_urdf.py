"""URDF / PartNet-Mobility reader: every quirk of the fixture folder, bad files raising a clear
ModelError, and forward kinematics against yourdfpy on generated folders of every category."""
from __future__ import annotations

import numpy as np
import pytest

from artpose.errors import ModelError
from artpose.shapes import CATEGORIES, make_instance
from artpose.urdf import load_model, read_mesh, resolve_urdf_path

yourdfpy = pytest.importorskip("yourdfpy")

# base_R_object of the fixed root joint rpy="pi/2 0 -pi/2", R = Rz(-pi/2) Ry(0) Rx(pi/2), by hand:
# object x -> base -y, object y (PartNet's up) -> base z, object z -> base -x
R_ROOT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


# ---------------------------------------------------------------- the quirks fixture
def test_quirks_structure(quirks_model):
    model = quirks_model
    # joints are listed before links and before their parents; order is still parent-first
    assert model.link_names == ["base", "link_2", "link_0", "link_1_helper", "link_1"]
    assert model.joint_names == ["joint_0", "joint_1", "joint_2"]
    assert [p.links for p in model.parts] == [("base", "link_2"), ("link_0",), ("link_1_helper",), ("link_1",)]
    assert model.root_part.frame_link == "base"
    # the helper link has no geometry; its part samples no points
    assert model.links["link_1_helper"].mesh.is_empty
    assert len(model.sample_part_points(10)[2]) == 0
    assert model.semantics == {"link_0": ("hinge", "rotation_door"), "link_1": ("hinge", "knob"),
                               "link_2": ("static", "cabinet_body")}


def test_quirks_limits(quirks_model):
    joints = quirks_model.joints
    # revolute limit without effort or velocity
    assert (joints["joint_0"].lower, joints["joint_0"].upper) == (0.0, 1.5707963)
    assert joints["joint_1"].range == (0.0, 0.01)
    # continuous joint without a limit: unbounded, range reported as [-pi, pi]
    assert joints["joint_2"].lower is None and not joints["joint_2"].bounded
    assert joints["joint_2"].range == (-np.pi, np.pi)
    np.testing.assert_allclose(joints["joint_0"].axis, [0, 1, 0])


def test_quirks_meshes(quirks_dir, quirks_model):
    links = quirks_model.links
    objs = {i: read_mesh(quirks_dir / "textured_objs" / f"original-{i}.obj") for i in range(1, 5)}
    # two visuals on one link (collision elements ignored; the MTL file named by the OBJs is missing)
    assert len(links["link_2"].mesh.faces) == len(objs[1].faces) + len(objs[2].faces) == 24
    assert len(links["link_0"].mesh.faces) == 12
    # package:// path, a visual origin 0.02 up the knob frame
    np.testing.assert_allclose(links["link_1"].mesh.vertices, objs[4].vertices + [0, 0, 0.02])
    # the door's visual origin undoes its joint origin: at q = 0 the door sits where the OBJ says,
    # in the object frame, turned into the base frame by the root rpy
    door_base = quirks_model.part_mesh_in_base()[1].vertices
    np.testing.assert_allclose(door_base, objs[3].vertices @ R_ROOT.T, atol=1e-12)


def test_quirks_root_rpy_and_a_posed_configuration(quirks_model):
    zero = quirks_model.forward_kinematics()
    np.testing.assert_allclose(zero["link_2"][:3, :3], R_ROOT, atol=1e-12)
    np.testing.assert_allclose(zero["link_2"][:3, 3], 0.0, atol=1e-12)
    q = quirks_model.configuration({"joint_0": np.pi / 2, "joint_1": 0.01, "joint_2": np.pi / 3})
    base_T = quirks_model.forward_kinematics(q)
    # door turned 90 deg about object y at object (-0.4, 0, 0.3); the helper sits (0.3, 0.2, 0.04)
    # from it, which the turn makes (0.04, 0.2, -0.3): object (-0.36, 0.2, 0), base (0, 0.36, 0.2)
    np.testing.assert_allclose(base_T["link_1_helper"][:3, 3], [0.0, 0.36, 0.2], atol=1e-12)
    np.testing.assert_allclose(base_T["link_1"][:3, 3], [0.0, 0.36, 0.2], atol=1e-12)
    # knob z: object y-turn maps z to x, the root maps object x to base -y
    np.testing.assert_allclose(base_T["link_1"][:3, 2], [0.0, -1.0, 0.0], atol=1e-12)
    # knob x: Rz(60) x = (0.5, .866, 0) -> turn -> (0, .866, -0.5) -> root -> (0.5, 0, .866)
    np.testing.assert_allclose(base_T["link_1"][:3, 0], [0.5, 0.0, np.sqrt(3) / 2], atol=1e-12)
    knob_centre = quirks_model.part_mesh_in_base(q)[3].vertices.mean(axis=0)
    np.testing.assert_allclose(knob_centre, [0.0, 0.34, 0.2], atol=1e-12)


def test_obj_in_the_wild_quads_groups_negative_indices_missing_texture(tmp_path):
    (tmp_path / "present.mtl").write_text("newmtl wood\nmap_Kd images/missing.png\n")
    (tmp_path / "part.obj").write_text(
        "mtllib present.mtl\no part\ng one\nusemtl wood\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
        "f 1/1/1 2/2/1 3/3/1 4/4/1\ng two\nf -5/1 -4/2 -1/3\n")
    mesh = read_mesh(tmp_path / "part.obj")
    assert len(mesh.faces) == 3  # the quad split in two, plus one triangle by negative indices
    assert mesh.triangle_areas.sum() == pytest.approx(1.5)


def test_resolve_paths(tmp_path, quirks_dir):
    assert resolve_urdf_path(quirks_dir) == quirks_dir / "mobility.urdf"
    assert resolve_urdf_path(quirks_dir / "mobility.urdf") == quirks_dir / "mobility.urdf"
    with pytest.raises(ModelError, match="found nothing"):
        resolve_urdf_path(tmp_path / "nowhere")
    with pytest.raises(ModelError, match="mobility.urdf"):
        resolve_urdf_path(tmp_path)


# ---------------------------------------------------------------- bad files
BOX_OBJ = "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1)) + \
    "f 1 2 4\nf 1 4 3\nf 5 7 8\nf 5 8 6\nf 1 5 6\nf 1 6 2\nf 3 4 8\nf 3 8 7\nf 1 3 7\nf 1 7 5\nf 2 6 8\nf 2 8 4\n"


def link(name, mesh="box.obj", extra=""):
    visual = f'<visual>{extra}<geometry><mesh filename="{mesh}"/></geometry></visual>' if mesh else ""
    return f'<link name="{name}">{visual}</link>'


def joint(name, parent, child, kind="revolute", extra='<limit lower="0" upper="1"/>', axis="0 0 1"):
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<axis xyz="{axis}"/>{extra}</joint>')


def write_urdf(folder, body: str, obj: str = BOX_OBJ):
    (folder / "box.obj").write_text(obj)
    (folder / "mobility.urdf").write_text(f'<?xml version="1.0"?><robot name="t">{body}</robot>')
    return folder


GOOD = link("a") + link("b") + joint("j", "a", "b")


def test_good_minimal_file_loads_with_scale_and_origin(tmp_path):
    body = link("a") + link("b", extra='<origin xyz="1 0 0" rpy="0 0 1.5707963267948966"/>').replace(
        'filename="box.obj"', 'filename="box.obj" scale="2 1 1"') + joint("j", "a", "b")
    model = load_model(write_urdf(tmp_path, body))
    verts = model.links["b"].mesh.vertices
    # scale first (x in 0..2), then the visual origin turns x into y and shifts by 1 along x
    np.testing.assert_allclose(verts.min(axis=0), [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(verts.max(axis=0), [1.0, 2.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("body, obj, message", [
    (link("r") + link("a") + link("b") + joint("j1", "a", "b", "fixed") + joint("j2", "b", "a", "fixed"),
     BOX_OBJ, "cycle"),
    (link("a") + link("b"), BOX_OBJ, "exactly one root"),
    (link("a") + link("b", mesh="missing.obj") + joint("j", "a", "b"), BOX_OBJ, "expected a file"),
    (GOOD, "# no faces\nv 0 0 0\n", "empty"),
    (link("a") + link("b") + joint("j", "a", "b", kind="floating"), BOX_OBJ, "expected type revolute"),
    (link("a") + link("b") + joint("j", "a", "b", extra='<origin xyz="0 0 abc"/><limit lower="0" upper="1"/>'),
     BOX_OBJ, "expected 3 numbers"),
    (link("a") + link("b") + joint("j", "a", "b", extra='<limit lower="0" upper="1.5x"/>'), BOX_OBJ,
     "expected a number"),
    (link("a") + link("b") + joint("j", "a", "b", extra='<origin xyz="0 0"/><limit lower="0" upper="1"/>'),
     BOX_OBJ, "expected 3 finite numbers"),
    (link("a") + link("b") + joint("j", "a", "b", extra='<origin rpy="nan 0 0"/><limit lower="0" upper="1"/>'),
     BOX_OBJ, "finite"),
    (link("a") + link("b") + joint("j", "a", "b", axis="0 0 0"), BOX_OBJ, "non-zero axis"),
    (link("a") + link("b") + joint("j", "a", "b", kind="prismatic", extra=""), BOX_OBJ, "expected a <limit"),
    (link("a") + link("b") + joint("j", "a", "c"), BOX_OBJ, "not defined"),
    (link("a", mesh=None) + link("b", mesh=None) + joint("j", "a", "b"), BOX_OBJ, "link with a mesh"),
    ("", BOX_OBJ, "at least one <link>"),
    (link("a") + link("b") + link("c") + joint("j", "a", "b")
     + joint("m", "a", "c", extra='<limit lower="-1" upper="0"/><mimic joint="j" multiplier="-1"/>'),
     BOX_OBJ, "mimic"),
])
def test_bad_files_raise_model_error(tmp_path, body, obj, message):
    with pytest.raises(ModelError, match=message):
        load_model(write_urdf(tmp_path, body, obj))


def test_unreadable_xml_raises(tmp_path):
    (tmp_path / "mobility.urdf").write_text("<robot><link name='a'></robot")
    with pytest.raises(ModelError, match="well-formed"):
        load_model(tmp_path)
    (tmp_path / "mobility.urdf").write_text("<sdf/>")
    with pytest.raises(ModelError, match="<robot>"):
        load_model(tmp_path)


# ---------------------------------------------------------------- against yourdfpy
def compare_with_yourdfpy(urdf_path, model, configurations):
    reference = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=True, load_meshes=False)
    assert set(reference.actuated_joint_names) == set(model.joint_names)
    for q in configurations:
        reference.update_cfg(model.joint_dict(q))
        ours = model.forward_kinematics(q)
        for name in model.link_names:
            np.testing.assert_allclose(ours[name], reference.get_transform(name, model.root_link), atol=1e-9,
                                       err_msg=f"{urdf_path}: link {name} at q={q}")


@pytest.mark.parametrize("category", CATEGORIES)
def test_forward_kinematics_matches_yourdfpy_on_generated_folders(tmp_path, category):
    folder = make_instance(category, 11, tmp_path / category)
    model = load_model(folder)
    rng = np.random.default_rng(0)
    ranges = model.joint_ranges()
    configurations = [ranges[:, 0], ranges[:, 1]] + [model.sample_configuration(rng) for _ in range(4)]
    compare_with_yourdfpy(folder / "mobility.urdf", model, configurations)
    # the configurations really move the object: a check that cannot pass with every q ignored
    assert not np.allclose(model.forward_kinematics_array(ranges[:, 0]), model.forward_kinematics_array(ranges[:, 1]))


def test_forward_kinematics_matches_yourdfpy_on_quirks(quirks_dir, quirks_model):
    rng = np.random.default_rng(1)
    configurations = [quirks_model.zero_configuration()] + [quirks_model.sample_configuration(rng) for _ in range(5)]
    compare_with_yourdfpy(quirks_dir / "mobility.urdf", quirks_model, configurations)


def test_mesh_windings_are_made_consistent_and_outward(quirks_dir, tmp_path):
    """The fixture's boxes are wound inwards (negative volume), as mesh files of real objects often
    are, and a file may mix windings; the child solvers read a face's normal as the side a camera
    can see. The reader rewinds them: every closed piece outwards, and a copy with every other face
    reversed loads the very same faces (mixed windings would mislead the joint solve's
    camera-facing association)."""
    import shutil

    import trimesh

    model = load_model(quirks_dir)
    for part in model.parts:
        if part.mesh.is_empty:
            continue
        for piece in trimesh.Trimesh(part.mesh.vertices, part.mesh.faces, process=False).split(only_watertight=False):
            piece.merge_vertices()
            assert piece.is_winding_consistent and piece.volume > 0
    mixed = tmp_path / "mixed"
    shutil.copytree(quirks_dir, mixed)
    for obj in (mixed / "textured_objs").glob("*.obj"):
        lines, k = [], 0
        for line in obj.read_text().splitlines():
            if line.startswith("f "):
                if k % 2 == 0:
                    first, *rest = line.split()
                    line = " ".join([first, *rest[::-1]])
                k += 1
            lines.append(line)
        obj.write_text("\n".join(lines) + "\n")
    again = load_model(mixed)
    for a, b in zip(model.parts, again.parts):
        assert np.array_equal(a.mesh.faces, b.mesh.faces) and np.array_equal(a.mesh.vertices, b.mesh.vertices)


def test_limits_in_reversed_order_are_read_as_the_same_range(tmp_path, caplog):
    body = link("a") + link("b") + joint("j", "a", "b", extra='<limit lower="1" upper="0.5"/>')
    with caplog.at_level("WARNING", logger="artpose.urdf"):
        model = load_model(write_urdf(tmp_path, body, BOX_OBJ))
    assert model.joints["j"].range == (0.5, 1.0)
    assert "read as [0.5, 1]" in caplog.text
