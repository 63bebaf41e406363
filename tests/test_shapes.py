"""Procedural categories: PartNet-Mobility layout, determinism, named parts and joint types,
realistic metric sizes, closed meshes, joints that open the way the real object does, and doors that
really hide the inside (ray casting)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from artpose.errors import ConfigError, OutputError
from artpose.geometry import directed_distances
from artpose.shapes import CATEGORIES, build_spec, make_instance
from artpose.urdf import load_model, read_mesh

R_ROOT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # base_R_object of PartNet's rpy
UP, FRONT, SIDE = np.array([0.0, 0, 1]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])

# category -> (child labels, joint type, joint axis direction in the base frame (sign free))
STRUCTURE = {
    "eyeglasses": (["temple_left", "temple_right"], "revolute", UP),
    "oven": (["door"], "revolute", SIDE),
    "washing_machine": (["door"], "revolute", UP),
    "laptop": (["screen"], "revolute", SIDE),
    "drawer": (["drawer_top", "drawer_middle", "drawer_bottom"], "prismatic", FRONT),
    "dishwasher": (["door"], "revolute", SIDE),
    "scissors": (["blade_upper"], "revolute", UP),
}
# category -> bounds (metres) of the zero-state bounding box extents along base (x = depth, y = width, z = height)
SIZES = {
    "eyeglasses": ((0.12, 0.12, 0.015), (0.22, 0.16, 0.06)),
    "oven": ((0.45, 0.5, 0.55), (0.75, 0.76, 0.9)),
    "washing_machine": ((0.48, 0.56, 0.8), (0.75, 0.65, 0.9)),
    "laptop": ((0.19, 0.3, 0.015), (0.28, 0.38, 0.035)),
    "drawer": ((0.4, 0.4, 0.5), (0.7, 0.8, 1.0)),
    "dishwasher": ((0.55, 0.55, 0.8), (0.72, 0.62, 0.88)),
    "scissors": ((0.12, 0.05, 0.004), (0.22, 0.1, 0.016)),
}


def folder_bytes(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def instances(tmp_path_factory):
    root = tmp_path_factory.mktemp("shapes")
    return {c: (make_instance(c, 0, root / c), load_model(root / c)) for c in CATEGORIES}


def test_categories_and_bad_arguments(tmp_path):
    assert CATEGORIES == ("eyeglasses", "oven", "washing_machine", "laptop", "drawer", "dishwasher", "scissors")
    with pytest.raises(ConfigError) as info:
        make_instance("bicycle", 0, tmp_path / "x")
    assert all(c in str(info.value) for c in CATEGORIES)
    for seed in (-1, 1.5, "3", True):
        with pytest.raises(ConfigError, match="seed"):
            make_instance("oven", seed, tmp_path / "x")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("category", CATEGORIES)
def test_same_seed_same_bytes_other_seed_other_object(tmp_path, category):
    a = folder_bytes(make_instance(category, 7, tmp_path / "a"))
    b = folder_bytes(make_instance(category, 7, tmp_path / "b"))
    assert a == b
    c = folder_bytes(make_instance(category, 8, tmp_path / "c"))
    assert c["mobility.urdf"] != a["mobility.urdf"]
    assert any(c[k] != a[k] for k in a if k.endswith(".obj"))


def test_rewriting_a_folder_replaces_it_whole(tmp_path):
    out = tmp_path / "obj"
    make_instance("drawer", 1, out)
    (out / "textured_objs" / "stale.obj").write_text("v 0 0 0\n")
    make_instance("scissors", 2, out)
    assert folder_bytes(out) == folder_bytes(make_instance("scissors", 2, tmp_path / "fresh"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fresh", "obj"]  # no staging folders left
    (tmp_path / "empty").mkdir()
    assert (make_instance("oven", 0, tmp_path / "empty") / "mobility.urdf").is_file()
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "notes.txt").write_text("keep me")
    with pytest.raises(OutputError, match="holds other files"):
        make_instance("oven", 0, tmp_path / "user")
    assert (tmp_path / "user" / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("category", CATEGORIES)
def test_partnet_mobility_layout(instances, category):
    folder, model = instances[category]
    labels, kind, _ = STRUCTURE[category]
    n = len(labels)
    assert model.root_link == "base" and model.links["base"].mesh.is_empty
    assert set(model.link_names) == {"base"} | {f"link_{i}" for i in range(n + 1)}
    body_joint = model.parent_joint[f"link_{n}"]
    assert body_joint.name == f"joint_{n}" and not body_joint.movable and body_joint.parent == "base"
    np.testing.assert_allclose(body_joint.parent_T_joint[:3, :3], R_ROOT, atol=1e-12)
    assert model.joint_names == [f"joint_{i}" for i in range(n)]
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["model_cat"] == category == model.category and meta["seed"] == 0
    assert model.semantics[f"link_{n}"][0] == "static"
    assert [model.semantics[f"link_{i}"] for i in range(n)] == [
        ("slider" if kind == "prismatic" else "hinge", label) for label in labels]
    # visual origins undo the joint origins: the OBJ files, in the object frame, turned by the root
    # rpy, are exactly the object at its zero state
    raw = np.concatenate([read_mesh(p).vertices for p in sorted((folder / "textured_objs").glob("*.obj"))]) @ R_ROOT.T
    posed = np.concatenate([m.vertices for m in model.part_mesh_in_base()])
    assert len(raw) == len(posed)
    assert directed_distances(raw, posed).max() < 1e-9 and directed_distances(posed, raw).max() < 1e-9


@pytest.mark.parametrize("category", CATEGORIES)
def test_named_parts_joint_types_and_axes(instances, category):
    _, model = instances[category]
    labels, kind, direction = STRUCTURE[category]
    assert len(model.parts) == 1 + len(labels)
    zero = model.forward_kinematics()
    for joint in model.movable_joints:
        assert joint.type.value == kind and joint.parent == f"link_{len(labels)}"
        axis_base = zero[joint.parent][:3, :3] @ joint.axis
        assert abs(abs(axis_base @ direction) - 1.0) < 1e-9
        lower, upper = joint.range
        assert lower < upper
    ranges = model.joint_ranges()
    if category in ("oven", "dishwasher", "washing_machine", "scissors"):
        assert np.all(ranges[:, 0] == 0.0) and np.all(np.radians(44) < ranges[:, 1])
        assert np.all(ranges[:, 1] < np.radians(111))
    if category == "laptop":  # no closed, degenerate states; opened up to ~130 degrees
        assert np.radians(10) < ranges[0, 0] < np.radians(25) and np.radians(115) < ranges[0, 1] < np.radians(136)
    if category == "eyeglasses":  # 0 = worn; fold inwards, open a little wider
        assert np.all(ranges[:, 0] < 0) and np.all(ranges[:, 0] > -0.25) and np.all(ranges[:, 1] > np.radians(75))
    if category == "drawer":
        depth = np.ptp(model.part_mesh_in_base()[0].vertices[:, 0])
        assert np.all(ranges[:, 0] == 0.0) and np.all((0.4 * depth < ranges[:, 1]) & (ranges[:, 1] < 0.85 * depth))


@pytest.mark.parametrize("category", CATEGORIES)
def test_realistic_sizes_vary_with_the_seed(tmp_path, category):
    lo, hi = (np.array(b) for b in SIZES[category])
    extents = []
    for seed in range(4):
        model = load_model(make_instance(category, seed, tmp_path / str(seed)))
        vertices = np.concatenate([m.vertices for m in model.part_mesh_in_base()])
        extent = np.ptp(vertices, axis=0)
        assert np.all(extent >= lo) and np.all(extent <= hi), f"{category} seed {seed}: extents {extent}"
        extents.append(extent)
        # meta.json's overall dimensions are the closed object's (depth: the body's, handles aside)
        dims = json.loads((tmp_path / str(seed) / "meta.json").read_text())["dimensions_m"]
        for name, axis in (("width", 1), ("height", 2), ("length", 0)):
            if name in dims:
                assert abs(dims[name] - extent[axis]) < 1e-4, f"{category} seed {seed}: {name} {dims[name]} vs {extent[axis]}"
    assert len({tuple(np.round(e, 4)) for e in extents}) == 4


@pytest.mark.parametrize("category", CATEGORIES)
def test_meshes_are_closed_solids_of_modest_size(instances, category):
    folder, model = instances[category]
    faces = sum(len(p.mesh.faces) for p in model.parts)
    assert 150 <= faces <= 5000
    for path in sorted((folder / "textured_objs").glob("*.obj")):
        mesh = read_mesh(path)  # each primitive is written with its own vertices: split by index
        for piece in trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).split(only_watertight=False):
            assert piece.is_watertight and piece.volume > 0, f"{path.name}: an open or inside-out piece"


def moving_part_vertices(model, q):
    return [m.vertices for m in model.part_mesh_in_base(q)[1:]]


def test_doors_swing_outwards_about_the_right_edge(instances):
    for category in ("oven", "dishwasher"):  # bottom hinge: the open door lies low, in front
        _, model = instances[category]
        closed, = moving_part_vertices(model, model.joint_ranges()[:, 0])
        opened, = moving_part_vertices(model, model.joint_ranges()[:, 1])
        assert opened[:, 2].max() < closed[:, 2].min() + 0.4 * np.ptp(closed[:, 2])
        assert opened[:, 0].max() > closed[:, 0].max() + 0.6 * np.ptp(closed[:, 2])
    _, washer = instances["washing_machine"]  # vertical hinge: the door keeps its height, swings out
    closed, = moving_part_vertices(washer, [0.0])
    opened, = moving_part_vertices(washer, [np.pi / 2])
    np.testing.assert_allclose([opened[:, 2].min(), opened[:, 2].max()], [closed[:, 2].min(), closed[:, 2].max()],
                               atol=1e-9)
    assert opened[:, 0].max() > closed[:, 0].max() + 0.8 * np.ptp(closed[:, 1])
    _, drawer = instances["drawer"]  # drawers slide straight out along the front
    travel = drawer.joint_ranges()[:, 1]
    for before, after, t in zip(moving_part_vertices(drawer, 0 * travel), moving_part_vertices(drawer, travel), travel):
        np.testing.assert_allclose(after - before, np.broadcast_to([t, 0.0, 0.0], after.shape), atol=1e-9)


def test_small_objects_articulate_plausibly(instances):
    _, laptop = instances["laptop"]  # at 90 degrees the screen stands upright behind the base
    screen, = moving_part_vertices(laptop, [np.pi / 2])
    base = laptop.part_mesh_in_base([np.pi / 2])[0].vertices
    assert np.ptp(screen[:, 2]) > 0.9 * np.ptp(base[:, 0]) and screen[:, 0].max() < base[:, 0].min() + 0.01
    assert screen[:, 2].min() > base[:, 2].max() - 0.005
    _, glasses = instances["eyeglasses"]  # folding brings the temples' ends inwards, past the middle
    fold = glasses.joint_ranges()[:, 1]
    worn_folded = zip(moving_part_vertices(glasses, 0 * fold), moving_part_vertices(glasses, fold))
    for side, (worn, folded) in zip((1, -1), worn_folded):
        assert np.all(side * worn[:, 1] > 0) and (side * folded[:, 1]).min() < 0
    _, scissors = instances["scissors"]  # opening spreads the blade tips and the finger loops apart
    closed = scissors.part_mesh_in_base([0.0])[1].vertices
    opened = scissors.part_mesh_in_base(scissors.joint_ranges()[:, 1])[1].vertices
    lower_loop_y = scissors.part_mesh_in_base()[0].vertices
    lower_loop_y = lower_loop_y[lower_loop_y[:, 0] < -0.02, 1].mean()
    handle, tip = closed[:, 0] < -0.02, closed[:, 0] > 0.03
    assert lower_loop_y < 0 < closed[handle, 1].mean() < opened[handle, 1].mean() - 0.01
    assert opened[tip, 1].mean() < closed[tip, 1].mean() - 0.02


def first_hit(model, q, origin, direction):
    """(part index or -1, hit point) of one ray against every part posed at q (Open3D ray casting)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for mesh in model.part_mesh_in_base(q):
        scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                            o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    answer = scene.cast_rays(o3d.core.Tensor(np.array([[*origin, *direction]], dtype=np.float32)))
    t = float(answer["t_hit"].numpy()[0])
    if not np.isfinite(t):
        return -1, None
    return int(answer["geometry_ids"].numpy()[0]), np.asarray(origin) + t * np.asarray(direction)


@pytest.mark.parametrize("category", ["oven", "dishwasher", "washing_machine"])
def test_closed_door_hides_the_inside(instances, category):
    """A ray from the front through the door hits the door when closed and, once the door is open,
    passes the front plane into the hollow body instead of stopping at a front wall."""
    _, model = instances[category]
    door = model.part_mesh_in_base()[1].vertices
    centre = 0.5 * (door.min(axis=0) + door.max(axis=0))  # above the oven shelf and dishwasher racks
    y, z = centre[1], centre[2] + 0.15 * np.ptp(door[:, 2]) * (category != "washing_machine")
    front = door[:, 0].min()  # the closed door's inner face
    assert first_hit(model, [0.0], [5.0, y, z], [-1.0, 0.0, 0.0])[0] == 1
    part, point = first_hit(model, model.joint_ranges()[:, 1], [5.0, y, z], [-1.0, 0.0, 0.0])
    assert part == 0 and point[0] < front - 0.005


def test_open_drawer_shows_its_inside(instances):
    """Looking down just in front of the cabinet: nothing while closed; the open drawer's floor, not
    a lid, once the middle drawer is pulled out."""
    _, model = instances["drawer"]
    cabinet = model.part_mesh_in_base()[0].vertices
    q = np.zeros(3)
    q[1] = model.joint_ranges()[1, 1]
    origin = [cabinet[:, 0].max() + 0.5 * q[1], cabinet[:, 1].max() - 0.06, 5.0]
    assert first_hit(model, np.zeros(3), origin, [0.0, 0.0, -1.0])[0] == -1
    part, point = first_hit(model, q, origin, [0.0, 0.0, -1.0])
    middle = model.part_mesh_in_base(q)[2].vertices
    assert part == 2 and point[2] < middle[:, 2].min() + 0.02


def test_build_spec_is_the_written_object(instances):
    spec = build_spec("drawer", 0)
    _, model = instances["drawer"]
    assert [c.label for c in spec.children] == STRUCTURE["drawer"][0]
    ours = np.concatenate([m.vertices for _, m in spec.body.visuals])
    body = model.part_mesh_in_base()[0].vertices
    np.testing.assert_allclose(np.sort(ours, axis=0), np.sort(body, axis=0), atol=2e-6)


def test_cli_shapes_make(tmp_path):
    from typer.testing import CliRunner

    from artpose.cli import app

    result = CliRunner().invoke(app, ["shapes", "make", "laptop", "--seed", "3", "--out", str(tmp_path / "lap")])
    assert result.exit_code == 0, result.output
    assert "2 parts" in result.output and "joint_0 revolute" in result.output
    assert folder_bytes(tmp_path / "lap") == folder_bytes(make_instance("laptop", 3, tmp_path / "again"))
    bad = CliRunner().invoke(app, ["shapes", "make", "bicycle", "--out", str(tmp_path / "x")])
    assert isinstance(bad.exception, ConfigError)
