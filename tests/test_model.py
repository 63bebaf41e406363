"""ArticulatedObject: tree order, rigid parts, forward kinematics (known poses, batches, fixed
links), joint states and seeded, area-weighted surface sampling."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from artpose.errors import ModelError
from artpose.geometry import is_rigid, make_pose
from artpose.model import ArticulatedObject, Joint, JointType, Link, Mesh


def box_mesh(half) -> Mesh:
    """Closed box centred at the origin with half extents ``half``."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * half
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(corners, faces)


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def joint(name, kind, parent, child, xyz, axis=(0, 0, 1), lower=None, upper=None, rotation=None):
    return Joint(name, JointType(kind), parent, child, make_pose(rotation, np.array(xyz, float)),
                 np.array(axis, float), lower, upper)


def make_object() -> ArticulatedObject:
    """base(+plate) -> arm (revolute z) (+tip) -> slider (prismatic x) -> helper (revolute y, no
    mesh) (+finger); base -> wheel (continuous x). Joints listed out of order on purpose."""
    links = [Link("finger", box_mesh([0.05, 0.05, 0.05])), Link("helper"),
             Link("base", box_mesh([0.5, 0.5, 0.1])), Link("plate", box_mesh([0.1, 0.1, 0.01])),
             Link("arm", box_mesh([0.5, 0.05, 0.05])), Link("tip", box_mesh([0.02, 0.02, 0.02])),
             Link("slider", box_mesh([0.1, 0.1, 0.1])), Link("wheel", box_mesh([0.2, 0.2, 0.2]))]
    joints = [
        joint("j_finger", "fixed", "helper", "finger", [0.0, 0.0, 0.3]),
        joint("j_helper", "revolute", "slider", "helper", [0.1, 0, 0], axis=(0, 1, 0), lower=-1.0, upper=1.0),
        joint("j_slide", "prismatic", "arm", "slider", [1.0, 0, 0], axis=(1, 0, 0), lower=0.0, upper=0.5),
        joint("j_tip", "fixed", "arm", "tip", [1.0, 0, 0.1], rotation=rot_z(0.3)),
        joint("j_arm", "revolute", "base", "arm", [0.5, 0, 0], lower=-2.0, upper=2.0),
        joint("j_plate", "fixed", "base", "plate", [0, 0, 0.2], rotation=rot_z(0.5)),
        joint("j_wheel", "continuous", "base", "wheel", [-0.5, 0, 0], axis=(1, 0, 0)),
    ]
    return ArticulatedObject("toy", links, joints)


@pytest.fixture(scope="module")
def toy() -> ArticulatedObject:
    return make_object()


def test_links_are_in_topological_order(toy):
    position = {name: i for i, name in enumerate(toy.link_names)}
    assert toy.link_names[0] == "base" == toy.root_link
    for name in toy.link_names[1:]:
        assert position[toy.parent_joint[name].parent] < position[name]
    assert sorted(toy.joint_names) == ["j_arm", "j_helper", "j_slide", "j_wheel"]
    order = {n: i for i, n in enumerate(toy.joint_names)}
    assert order["j_arm"] < order["j_slide"] < order["j_helper"]


def test_fixed_joints_merge_links_into_parts(toy):
    groups = {p.frame_link: set(p.links) for p in toy.parts}
    assert groups == {"base": {"base", "plate"}, "arm": {"arm", "tip"}, "slider": {"slider"},
                      "helper": {"helper", "finger"}, "wheel": {"wheel"}}
    assert toy.root_part.frame_link == "base" and toy.root_part.joint is None
    helper = toy.parts[toy.part_of_link["finger"]]
    assert helper.joint == "j_helper"
    assert toy.parts[toy.parent_part(helper)].frame_link == "slider"
    assert toy.parent_part(toy.root_part) is None
    # a part's mesh holds its links' meshes in the part frame: the finger box sits 0.3 above helper
    assert len(helper.mesh.faces) == 12
    np.testing.assert_allclose(helper.mesh.vertices.mean(axis=0), [0.0, 0.0, 0.3], atol=1e-12)
    # the plate (fixed 0.2 above the base, turned 0.5 about z) is part of the root part's mesh
    plate = box_mesh([0.1, 0.1, 0.01]).transformed(make_pose(rot_z(0.5), [0.0, 0.0, 0.2])).vertices
    root = toy.root_part.mesh.vertices
    assert len(toy.root_part.mesh.faces) == 24
    assert np.all(np.min(np.linalg.norm(plate[:, None] - root[None], axis=-1), axis=1) < 1e-12)


def test_forward_kinematics_known_configuration(toy):
    q = toy.configuration({"j_arm": np.pi / 2, "j_slide": 0.2, "j_helper": np.pi / 2, "j_wheel": np.pi})
    base_T = toy.forward_kinematics(q)
    # arm: hinge at (0.5, 0, 0) turned 90 deg about z, so arm +x points along base +y
    np.testing.assert_allclose(base_T["arm"][:3, 3], [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(base_T["arm"][:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    # slider: 1.0 + 0.2 along the arm
    np.testing.assert_allclose(base_T["slider"][:3, 3], [0.5, 1.2, 0.0], atol=1e-12)
    # helper: 0.1 further, then 90 deg about y; finger sits 0.3 along the helper's z
    np.testing.assert_allclose(base_T["helper"][:3, 3], [0.5, 1.3, 0.0], atol=1e-12)
    # helper z = Rz(90) Ry(90) z = Rz(90) x = y
    np.testing.assert_allclose(base_T["finger"][:3, 3], [0.5, 1.6, 0.0], atol=1e-12)
    # wheel: pi about x flips y and z
    np.testing.assert_allclose(base_T["wheel"][:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    # fixed tip: 1.0 along the arm and 0.1 up, turned 0.3 about z on top of the arm
    np.testing.assert_allclose(base_T["tip"][:3, 3], [0.5, 1.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(base_T["tip"][:3, :3], rot_z(np.pi / 2 + 0.3), atol=1e-12)
    for pose in base_T.values():
        assert is_rigid(pose)


configs = st.lists(st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4), min_size=1, max_size=6)


@settings(max_examples=25, deadline=None)
@given(configs)
def test_batched_forward_kinematics_equals_loop(qs):
    toy = make_object()
    q = np.array(qs)
    batch = toy.forward_kinematics_array(q)
    assert batch.shape == (len(q), len(toy.link_names), 4, 4)
    for b, q_b in enumerate(q):
        np.testing.assert_allclose(batch[b], toy.forward_kinematics_array(q_b), atol=1e-12)
    parts = toy.part_poses(q)
    for part, pose in zip(toy.parts, parts):
        np.testing.assert_allclose(pose, batch[:, toy.link_names.index(part.frame_link)], atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4))
def test_fixed_links_move_with_their_part(q_list):
    toy = make_object()
    base_T = toy.forward_kinematics(np.array(q_list))
    for name in toy.link_names:
        frame = toy.parts[toy.part_of_link[name]].frame_link
        np.testing.assert_allclose(base_T[name], base_T[frame] @ toy.frame_T_link[name], atol=1e-12)


def test_continuous_joint_is_periodic_and_revolute_is_not_clipped(toy):
    q = toy.configuration({"j_wheel": 0.4, "j_arm": 0.3})
    q2 = toy.configuration({"j_wheel": 0.4 + 2 * np.pi, "j_arm": 0.3})
    np.testing.assert_allclose(toy.forward_kinematics_array(q), toy.forward_kinematics_array(q2), atol=1e-12)
    far = toy.forward_kinematics({"j_arm": 3.0})["arm"]  # outside [-2, 2]: FK follows q as given
    np.testing.assert_allclose(far[:3, :3], rot_z(3.0), atol=1e-12)


def test_joint_states_and_ranges(toy):
    ranges = dict(zip(toy.joint_names, toy.joint_ranges().tolist()))
    assert ranges == {"j_arm": [-2.0, 2.0], "j_slide": [0.0, 0.5], "j_helper": [-1.0, 1.0],
                      "j_wheel": [-np.pi, np.pi]}
    q = toy.configuration({"j_slide": 0.25})
    assert toy.joint_dict(q) == {"j_arm": 0.0, "j_slide": 0.25, "j_helper": 0.0, "j_wheel": 0.0}
    np.testing.assert_array_equal(toy.configuration(None), np.zeros(4))
    np.testing.assert_array_equal(toy.configuration(toy.joint_dict(q)), q)
    assert toy.joints["j_slide"].clip(0.9) == 0.5 and toy.joints["j_wheel"].clip(9.0) == 9.0
    rng = np.random.default_rng(3)
    samples = np.array([toy.sample_configuration(rng) for _ in range(50)])
    assert np.all(samples >= toy.joint_ranges()[:, 0]) and np.all(samples <= toy.joint_ranges()[:, 1])
    with pytest.raises(ModelError, match="unknown"):
        toy.configuration({"j_nope": 1.0})
    with pytest.raises(ModelError, match="expected 4 joint states"):
        toy.configuration(np.zeros(3))


@pytest.mark.parametrize("links, joints, message", [
    (["a", "a"], [], "unique link names"),
    (["a", "b"], [("j", "a", "c")], "not defined"),
    (["a", "b", "c"], [("j1", "a", "c"), ("j2", "b", "c")], "two parent joints"),
    (["r", "a", "b"], [("j1", "r", "a"), ("j2", "a", "b"), ("j3", "b", "a")], "two parent joints"),
    (["r", "a", "b"], [("j1", "a", "b"), ("j2", "b", "a")], "cycle"),
    (["a", "b", "c"], [("j1", "a", "b")], "exactly one root"),
    (["a", "b", "c"], [("j", "a", "b"), ("j", "a", "c")], "unique joint names"),
])
def test_malformed_trees_raise(links, joints, message):
    with pytest.raises(ModelError, match=message):
        ArticulatedObject("bad", [Link(n) for n in links],
                          [joint(n, "fixed", p, c, [0, 0, 0]) for n, p, c in joints])


def test_mesh_sampling_is_area_weighted_on_the_surface_and_seeded():
    # two triangles in z = 0 with areas 0.5 and 1.5
    mesh = Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [5, 1, 0]], float),
                np.array([[0, 1, 2], [3, 4, 5]]))
    np.testing.assert_allclose(mesh.triangle_areas, [0.5, 1.5])
    points = mesh.sample(4000, np.random.default_rng(0))
    on_big = points[:, 0] >= 5.0
    assert abs(on_big.mean() - 0.75) < 0.03  # 4.4 binomial standard deviations
    assert np.all(points[:, 2] == 0.0)
    small, big = points[~on_big], points[on_big] - [5, 0, 0]
    assert np.all(small.sum(axis=1) <= 1 + 1e-12) and np.all(small >= 0)
    assert np.all(big[:, 0] / 3 + big[:, 1] <= 1 + 1e-12) and np.all(big[:, :2] >= 0)
    np.testing.assert_array_equal(points, mesh.sample(4000, np.random.default_rng(0)))
    assert not np.array_equal(points, mesh.sample(4000, np.random.default_rng(1)))
    assert Mesh.empty().sample(10, np.random.default_rng(0)).shape == (0, 3)


def test_part_points_are_seeded_and_in_the_part_frame(toy):
    points = toy.sample_part_points(200, seed=5)
    again = toy.sample_part_points(200, seed=5)
    other = toy.sample_part_points(200, seed=6)
    assert [len(p) for p in points] == [200] * len(toy.parts)
    for a, b, c in zip(points, again, other):
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(a, c)
    wheel = points[toy.part_of_link["wheel"]]  # box of half size 0.2 about the wheel frame
    np.testing.assert_allclose(np.abs(wheel).max(axis=1), 0.2, atol=1e-12)


def test_surface_sampling_follows_configuration_and_area(toy):
    q = toy.configuration({"j_arm": 1.0, "j_slide": 0.4, "j_helper": -0.7, "j_wheel": 2.0})
    points, labels = toy.sample_surface(6000, seed=2, q=q)
    again, labels_again = toy.sample_surface(6000, seed=2, q=q)
    np.testing.assert_array_equal(points, again)
    np.testing.assert_array_equal(labels, labels_again)
    areas = np.array([p.mesh.triangle_areas.sum() for p in toy.parts])
    fractions = np.bincount(labels, minlength=len(toy.parts)) / len(labels)
    sigma = np.sqrt(areas / areas.sum() * (1 - areas / areas.sum()) / len(labels))
    assert np.all(np.abs(fractions - areas / areas.sum()) < 5 * sigma + 1e-9)
    # the wheel's points lie on its box once moved back into the wheel frame
    base_T_wheel = toy.forward_kinematics(q)["wheel"]
    wheel = points[labels == toy.part_of_link["wheel"]]
    in_wheel = (wheel - base_T_wheel[:3, 3]) @ base_T_wheel[:3, :3]
    np.testing.assert_allclose(np.abs(in_wheel).max(axis=1), 0.2, atol=1e-9)


def test_diagonal_and_meshes_in_base(toy):
    single = ArticulatedObject("one", [Link("b", box_mesh([1.0, 2.0, 2.0]))], [])
    assert single.diagonal == pytest.approx(6.0)
    assert single.num_joints == 0 and single.forward_kinematics()["b"].shape == (4, 4)
    meshes = toy.part_mesh_in_base(toy.configuration({"j_wheel": np.pi / 2}))
    wheel = meshes[toy.part_of_link["wheel"]]
    np.testing.assert_allclose(wheel.vertices.mean(axis=0), [-0.5, 0.0, 0.0], atol=1e-12)
    shifted = box_mesh([1, 1, 1]).transformed(make_pose(None, [3, 0, 0]))
    merged = Mesh.concatenate([box_mesh([1, 1, 1]), Mesh.empty(), shifted])
    assert merged.faces.max() == 15 and len(merged.faces) == 24
    assert merged.triangle_areas.sum() == pytest.approx(48.0)


def test_a_joint_axis_is_made_unit_and_a_zero_axis_refused():
    """URDF axes are normalised by the reader; a Joint built in code must be too, else a revolute
    joint's (0, 0, 2) would make forward kinematics non-rigid."""
    joint = Joint("j", JointType.REVOLUTE, "a", "b", np.eye(4), np.array([0.0, 0.0, 2.0]), -1.0, 1.0)
    assert np.array_equal(joint.axis, [0.0, 0.0, 1.0])
    model = ArticulatedObject("toy", [Link("a"), Link("b", Mesh(np.eye(3), np.array([[0, 1, 2]])))], [joint])
    for pose in model.forward_kinematics(np.array([0.5])).values():
        assert is_rigid(pose, 1e-9)
    for bad in (np.zeros(3), np.array([np.nan, 0.0, 1.0]), np.array([1.0, 0.0])):
        with pytest.raises(ModelError, match="expected a finite, non-zero 3-vector axis"):
            Joint("j", JointType.PRISMATIC, "a", "b", np.eye(4), bad, 0.0, 1.0)


def test_joint_limits_are_checked_when_built_in_code():
    """The URDF reader requires limits on revolute and prismatic joints; a Joint built in code gets the
    same check: an unlimited slide would be searched over an invented range, whatever the object's size."""
    z = np.array([0.0, 0.0, 1.0])
    with pytest.raises(ModelError, match="expected lower and upper limits .metres. for a prismatic joint"):
        Joint("slide", JointType.PRISMATIC, "a", "b", np.eye(4), z)
    with pytest.raises(ModelError, match="expected lower and upper limits"):
        Joint("slide", JointType.PRISMATIC, "a", "b", np.eye(4), z, 0.0, None)
    with pytest.raises(ModelError, match="expected both limits or neither"):
        Joint("door", JointType.REVOLUTE, "a", "b", np.eye(4), z, 0.0, None)
    for lower, upper in ((0.5, 0.1), (0.0, np.inf), (np.nan, 1.0)):
        with pytest.raises(ModelError, match="expected finite limits with lower <= upper"):
            Joint("door", JointType.REVOLUTE, "a", "b", np.eye(4), z, lower, upper)
    with pytest.raises(ModelError, match="expected physical limits"):  # sample_configuration overflowed
        Joint("slide", JointType.PRISMATIC, "a", "b", np.eye(4), z, -1e308, 1e308)
    free = Joint("knob", JointType.REVOLUTE, "a", "b", np.eye(4), z)
    assert free.is_circular and free.range == (-np.pi, np.pi)
    assert Joint("slide", JointType.PRISMATIC, "a", "b", np.eye(4), z, -0.05, 0.3).range == (-0.05, 0.3)
