"""artpose.kinematics: forward kinematics of parts, analytic jacobians against numerical ones, and
known-configuration solves of both child solvers (quirks fixture, procedural shapes, a hand-made
chain with a continuous joint)."""
from __future__ import annotations

import textwrap

import gtsam
import numpy as np
import pytest
import trimesh

from artpose.errors import ConfigError
from artpose.geometry import axis_angle_matrix, make_pose, rotation_error_deg, wrap_angle
from artpose.kinematics import ChildSolver, EnergySolver, GtsamJointSolver, KinematicSolution
from artpose.kinematics.gtsam_factors import part_error, part_residual
from artpose.kinematics.samples import part_samples, subsample
from artpose.kinematics.scan import FreeSpace, feasible_state, free_space_scan, joint_candidates, prior_state, refine_scan
from artpose.kinematics.tree import KinematicTree
from artpose.urdf import load_model
from kinematics_helpers import synthetic_observation, visible_fraction

Q_QUIRKS = np.array([0.9, 0.005, 1.2])  # door (revolute), helper (prismatic 0..1 cm), knob (continuous)
# the helper away from its prior (the range centre, 0.005): only the knob's points can put it there
Q_QUIRKS_OFF_PRIOR = np.array([0.9, 0.008, 1.2])


def _root_error_deg(solution, truth, model):
    return float(rotation_error_deg(solution.camera_T_root, truth.camera_T_link[model.root_link]))


# ---------------------------------------------------------------- forward kinematics and jacobians
def test_tree_poses_match_model_forward_kinematics(quirks_model):
    tree = KinematicTree(quirks_model)
    rng = np.random.default_rng(3)
    camera_T_root = make_pose(axis_angle_matrix(np.array([0.0, 0.6, 0.8]), 0.7), rng.normal(size=3))
    q = quirks_model.sample_configuration(rng)
    camera_T_part, _ = tree.poses(camera_T_root, q)
    expected = [camera_T_root @ T for T in quirks_model.part_poses(q)]
    np.testing.assert_allclose(camera_T_part, np.stack(expected), atol=1e-12)
    assert tree.chain_joints(3) == [0, 1, 2]  # knob hangs from helper, helper from door
    assert tree.subtree(1) == [1, 2, 3]


def test_tree_poses_are_kept_for_the_same_values_and_recomputed_for_others(quirks_model):
    """The factors of one graph evaluation share a forward kinematics: the same (root, q) returns the
    same read-only arrays, other values fresh ones that match the model's own kinematics."""
    tree = KinematicTree(quirks_model)
    camera_T_root = make_pose(axis_angle_matrix(np.array([0.0, 0.6, 0.8]), 0.7), np.array([0.1, 0.0, 2.0]))
    first = tree.poses(camera_T_root, Q_QUIRKS)
    assert tree.poses(camera_T_root.copy(), Q_QUIRKS.copy())[0] is first[0]
    with pytest.raises(ValueError):
        first[0][1, 0, 3] = 5.0  # read-only: no caller can change what the next one gets
    for q in (Q_QUIRKS_OFF_PRIOR, Q_QUIRKS):
        camera_T_part, _ = tree.poses(camera_T_root, q)
        expected = [camera_T_root @ T for T in quirks_model.part_poses(q)]
        np.testing.assert_allclose(camera_T_part, np.stack(expected), atol=1e-12)
    moved_root = camera_T_root.copy()
    moved_root[0, 3] += 0.5
    np.testing.assert_allclose(tree.poses(moved_root, Q_QUIRKS)[0][:, 0, 3] - first[0][:, 0, 3], 0.5, atol=1e-12)


def _numerical_jacobians(tree, part, camera_T_root, q, x, n, y, scale, plane, eps=1e-6):
    pose = gtsam.Pose3(camera_T_root)
    root = np.zeros((len(part_residual(tree, part, camera_T_root, q, x, n, y, scale, plane)), 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        plus = part_residual(tree, part, pose.retract(d).matrix(), q, x, n, y, scale, plane)
        minus = part_residual(tree, part, pose.retract(-d).matrix(), q, x, n, y, scale, plane)
        root[:, k] = (plus - minus) / (2 * eps)
    joints = []
    for j in tree.chain_joints(part):
        dq = np.zeros_like(q)
        dq[j] = eps
        plus = part_residual(tree, part, camera_T_root, q + dq, x, n, y, scale, plane)
        minus = part_residual(tree, part, camera_T_root, q - dq, x, n, y, scale, plane)
        joints.append((plus - minus) / (2 * eps))
    return root, joints


@pytest.mark.parametrize("plane", [True, False], ids=["point-to-plane", "point-to-point"])
@pytest.mark.parametrize("part", [0, 1, 3])
def test_part_residual_jacobians_match_numerical_derivatives(quirks_model, plane, part):
    tree = KinematicTree(quirks_model)
    rng = np.random.default_rng(part)
    axis = np.array([0.3, -0.5, 0.81])
    camera_T_root = make_pose(axis_angle_matrix(axis / np.linalg.norm(axis), 1.1), rng.normal(size=3))
    q = np.array([0.7, 0.004, -2.0])
    x = rng.normal(size=(7, 3))
    n = rng.normal(size=(7, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    y = rng.normal(size=(7, 3))
    scale = rng.uniform(0.5, 2.0, size=7)
    jacobians = [None] * (1 + len(tree.chain[part]))
    part_residual(tree, part, camera_T_root, q, x, n, y, scale, plane, jacobians)
    root, joints = _numerical_jacobians(tree, part, camera_T_root, q, x, n, y, scale, plane)
    np.testing.assert_allclose(jacobians[0], root, atol=1e-6)
    for analytic, numerical in zip(jacobians[1:], joints):
        np.testing.assert_allclose(analytic[:, 0], numerical, atol=1e-6)


def test_custom_factor_linearizes_to_the_analytic_jacobians(quirks_model):
    """The factor as GTSAM sees it: keys in chain order, whitened jacobians equal to ours."""
    from functools import partial

    tree = KinematicTree(quirks_model)
    rng = np.random.default_rng(0)
    camera_T_root = make_pose(np.eye(3), np.array([0.1, 0.2, 2.0]))
    q = np.array([0.4, 0.002, 0.5])
    x, y = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    n = rng.normal(size=(5, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    scale = np.ones(5)
    joints = tree.chain_joints(3)
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(5), [0] + [1 + j for j in joints],
                                partial(part_error, tree, 3, x, n, y, scale, True))
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3(camera_T_root))
    for j in range(3):
        values.insert(1 + j, float(q[j]))
    linear = factor.linearize(values)
    a, b = linear.jacobian()
    root, numerical = _numerical_jacobians(tree, 3, camera_T_root, q, x, n, y, scale, True)
    np.testing.assert_allclose(a, np.hstack([root] + [c[:, None] for c in numerical]), atol=1e-6)
    np.testing.assert_allclose(-b, part_residual(tree, 3, camera_T_root, q, x, n, y, scale, True), atol=1e-12)


# ---------------------------------------------------------------- scans
def test_refine_scan_finds_a_narrow_basin_between_grid_points():
    from artpose.model import Joint, JointType

    joint = Joint("j", JointType.REVOLUTE, "a", "b", np.eye(4), np.array([0.0, 0.0, 1.0]), 0.0, 1.0)
    truth = 0.537
    cost = lambda s: np.minimum(np.abs(np.asarray(s) - truth) * 50.0, 1.0) + 0.1 * np.asarray(s)  # noqa: E731
    states = joint_candidates(joint, 12)
    best, value = refine_scan(joint, states, cost(states), cost)
    assert abs(best - truth) < 0.5 * (states[1] - states[0]) / 4 + 1e-9
    assert value <= cost(states).min()


def test_free_space_rules_out_states_that_hide_observed_points():
    # a wall of observed points at z = 2; a plate at z = 1 in front of it would hide it
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 30), np.linspace(-0.5, 0.5, 30)), -1).reshape(-1, 2)
    wall = np.column_stack([grid, np.full(len(grid), 2.0)])
    space = FreeSpace(wall, margin=0.02)
    plate = np.column_stack([grid * 0.2, np.full(len(grid), 1.0)])
    facing = np.tile([0.0, 0.0, -1.0], (len(plate), 1))
    assert space.violations(plate, facing) > 0.9          # in front of the wall: it would hide it
    assert space.violations(plate + [0, 0, 2.0], facing) < 0.05  # behind the wall: hidden
    assert space.violations(plate + [3.0, 0, 0], facing) > 0.9   # off to the side: seen against nothing
    states = np.linspace(0, 1, 11)
    assert feasible_state(states, np.where(states > 0.6, 0.0, 0.5)) == pytest.approx(0.8)


# ---------------------------------------------------------------- the joint solve
def test_gtsam_solver_recovers_every_joint_of_the_quirks_fixture(quirks_model):
    q = Q_QUIRKS_OFF_PRIOR
    assert abs(q[1] - prior_state(quirks_model.movable_joints[1])) > 0.002  # not the state it starts from
    obs, truth = synthetic_observation(quirks_model, q, seed=1, init_error=(np.radians(15), 0.03))
    solver = GtsamJointSolver()
    assert isinstance(solver, ChildSolver)
    solution = solver.solve(quirks_model, obs, obs.init_root_pose)
    assert isinstance(solution, KinematicSolution)
    assert _root_error_deg(solution, truth, quirks_model) < 1.0
    assert abs(np.degrees(solution.q[0] - q[0])) < 1.0
    assert abs(solution.q[1] - q[1]) < 0.001  # helper link: seen only through the knob (10 % of its range)
    assert solution.unobserved_parts == []
    assert 0.0 <= solution.q[1] <= 0.01


def test_unobserved_parts_are_listed_and_kept_at_the_prior_or_out_of_sight(quirks_model):
    """The door and everything on it unseen: all listed, states within their limits; the energy
    solver with ``free_space=False`` keeps every unseen joint at its prior (range centre, 0 for the
    continuous knob); the joint solve and the energy solver keep the door where it least conflicts
    with the observed free space -- out of sight behind the body, not closed over its front and not
    at the prior."""
    model = quirks_model
    obs, _ = synthetic_observation(model, Q_QUIRKS, seed=2, drop_parts=(1, 3), init_error=(0.1, 0.02))
    solutions = {}
    for name, solver in (("gtsam", GtsamJointSolver()), ("energy", EnergySolver()),
                         ("prior", EnergySolver(free_space=False))):
        solution = solutions[name] = solver.solve(model, obs, obs.init_root_pose)
        assert set(solution.unobserved_parts) == {"link_0", "link_1_helper", "link_1"}
        for joint, value in zip(model.movable_joints, solution.q):
            lo, hi = joint.range
            assert lo - 1e-9 <= value <= hi + 1e-9
    priors = np.array([np.pi / 4, 0.005, 0.0])  # [0, pi/2] and [0, 0.01] halved; continuous: 0
    np.testing.assert_allclose(solutions["prior"].q, priors, atol=1e-6)
    samples = part_samples(model)
    models = [subsample(p, 300) for p in samples.points]
    normals = [subsample(n, 300) for n in samples.normals]
    space = FreeSpace(obs.points, 0.02 * model.diagonal)
    energy = solutions["energy"]
    states = np.concatenate([joint_candidates(model.movable_joints[0], 181), [energy.q[0], priors[0]]])
    violations = free_space_scan(model, 1, energy.camera_T_root, priors, states, models, normals, [1, 3], space)
    assert violations[-2] <= violations[:-2].min() + 0.05 and violations[-1] > violations[-2] + 0.05
    # the joint solve: free-space violations (observed points the door would hide, or rays where
    # nothing was seen that it would fill) over a fine scan of the door, at the solved root
    solution = solutions["gtsam"]
    door = solution.q[0]
    states = np.concatenate([joint_candidates(model.movable_joints[0], 181), [door, priors[0]]])
    violations = free_space_scan(model, 1, solution.camera_T_root, priors, states, models, normals, [1, 3], space)
    least, at_door, at_prior = violations[:-2].min(), violations[-2], violations[-1]
    assert at_door <= least + 0.05  # among the least conflicting states (the rule's tolerance: 0.02)
    assert at_prior > at_door + 0.05 and abs(door - priors[0]) > 0.2  # the prior conflicts more: moved off it
    # independently, a ray cast through the body's mesh: there the door (and knob) is nearly hidden
    # behind the body (under a tenth of its camera-facing surface visible), while closed (its lower limit) it
    # would face the camera in full
    assert visible_fraction(model, solution.camera_T_root, solution.q, [1, 3], [0]) < 0.1
    closed = np.array([0.0, solution.q[1], solution.q[2]])
    assert visible_fraction(model, solution.camera_T_root, closed, [1, 3], [0]) > 0.9
    # the door alone unseen: listed, but its state still follows from the knob on it
    obs, _ = synthetic_observation(quirks_model, Q_QUIRKS, seed=2, drop_parts=(1,), init_error=(0.1, 0.02))
    solution = GtsamJointSolver().solve(quirks_model, obs, obs.init_root_pose)
    assert solution.unobserved_parts == ["link_0"]
    assert abs(np.degrees(solution.q[0] - Q_QUIRKS[0])) < 3.0


@pytest.fixture(scope="module")
def asymmetric_knob_model(quirks_dir, tmp_path_factory):
    """The quirks fixture with its knob (a cube, the same turned 90 deg) made a bar on one side of the
    axis (x in [-0.03, 0.09]), so the knob's angle shows in its points."""
    import shutil

    folder = tmp_path_factory.mktemp("asym") / "quirks"
    shutil.copytree(quirks_dir, folder)
    obj = folder / "textured_objs" / "original-4.obj"
    faces = [line for line in obj.read_text().splitlines() if line.startswith("f ")]
    corners = [(x, y, z) for x in (-0.03, 0.09) for y in (-0.015, 0.015) for z in (-0.02, 0.02)]
    obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in corners) + "\n".join(faces) + "\n")
    return load_model(folder)


@pytest.mark.parametrize("knob, seed", [(3.05, 2), (3.13, 2), (3.13, 4)])
def test_a_barely_seen_continuous_joint_near_pi_keeps_its_prior_across_the_wrap(asymmetric_knob_model, knob, seed):
    """A part seen by fewer than few_points gets a firm prior at its scanned state; for a continuous
    joint near +-pi that prior must be the representative nearest the (wrapped) state: unwrapped,
    it would sit 2 pi away once the state crossed +-pi and pull the knob round (here 10 knob points,
    the true root given)."""
    model = asymmetric_knob_model
    q = np.array([0.6, 0.005, knob])
    obs, truth = synthetic_observation(model, q, seed=seed, keep_per_part={3: 10})
    solution = GtsamJointSolver(refine_root=False).solve(model, obs, truth.camera_T_link[model.root_link])
    assert abs(np.degrees(wrap_angle(solution.q[2] - knob))) < 3.0


@pytest.mark.parametrize("seed", [1])
def test_rescan_at_the_refined_root_puts_a_child_back_in_its_basin(asymmetric_knob_model, seed):
    """The first scan runs at the initial root: 10 deg / 2 % off, it can turn the knob half round
    (as it does in this case without a rescan), and the rounds stay in that basin though the root
    ends within a degree. ``rescan=True`` scans again at the refined root and solves on from
    there when that fits better."""
    model = asymmetric_knob_model
    q = np.array([0.6, 0.005, 0.0])
    obs, truth = synthetic_observation(model, q, seed=seed)
    rng = np.random.default_rng(1000 + seed)
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    camera_T_root = truth.camera_T_link[model.root_link]
    init = camera_T_root.copy()
    init[:3, :3] = axis_angle_matrix(axis / np.linalg.norm(axis), np.radians(10.0)) @ camera_T_root[:3, :3]
    init[:3, 3] += 0.02 * model.diagonal * shift / np.linalg.norm(shift)
    obs.init_root_pose = init  # the observation carries it too, as in the pipeline (not the truth)
    solution = GtsamJointSolver(rescan=True).solve(model, obs, init)
    assert solution.extras["rescanned"]
    assert abs(np.degrees(wrap_angle(solution.q[2]))) < 3.0
    assert _root_error_deg(solution, truth, model) < 0.5


def test_joint_limits_are_respected_at_a_limit(quirks_model):
    q = np.array([quirks_model.movable_joints[0].range[1], 0.01, 0.3])  # door and helper at their upper limits
    obs, _ = synthetic_observation(quirks_model, q, seed=4, init_error=(np.radians(10), 0.02))
    solution = GtsamJointSolver().solve(quirks_model, obs, obs.init_root_pose)
    assert solution.q[0] <= quirks_model.movable_joints[0].range[1] + 1e-12
    assert solution.q[1] <= 0.01 + 1e-12
    assert abs(np.degrees(solution.q[0] - q[0])) < 1.5
    assert abs(solution.q[1] - q[1]) < 0.001  # the helper at its limit too, not left at its prior (0.005)


def test_a_half_turned_root_is_recovered_through_the_children(quirks_model):
    """The body is a box: turned half round it fits its own points as well; the door decides."""
    obs, truth = synthetic_observation(quirks_model, Q_QUIRKS, seed=5)
    tree = KinematicTree(quirks_model)
    solver = GtsamJointSolver()
    samples = part_samples(quirks_model)
    centre = samples.points[0].mean(axis=0)
    axis = np.linalg.svd(samples.points[0] - centre)[2][0]
    flip = make_pose(axis_angle_matrix(axis, np.pi), centre - axis_angle_matrix(axis, np.pi) @ centre)
    flipped = truth.camera_T_link[quirks_model.root_link] @ flip
    obs.init_root_pose = None
    solution = solver.solve(quirks_model, obs, flipped)
    assert _root_error_deg(solution, truth, quirks_model) < 1.0
    assert solution.extras["root_candidates"] > 1 and tree.num_parts == 4


def test_energy_solver_recovers_the_door_with_the_root_fixed(quirks_model):
    """Six views: the door's state from a two-sided chamfer on 1500 samples of a 2 cm plate seen
    from one side."""
    errors = []
    for seed in range(6):
        obs, truth = synthetic_observation(quirks_model, Q_QUIRKS, seed=seed)
        solution = EnergySolver().solve(quirks_model, obs, truth.camera_T_link[quirks_model.root_link])
        np.testing.assert_array_equal(solution.camera_T_root, truth.camera_T_link[quirks_model.root_link])
        assert solution.extras["evaluations"] > 0
        errors.append(abs(np.degrees(solution.q[0] - Q_QUIRKS[0])))
    assert np.mean(errors) < 1.3 and max(errors) < 2.6, np.round(errors, 2)


def test_refine_scan_also_looks_beside_the_lowest_states():
    """A narrow basin between two grid states on a slope shows no local minimum in the coarse scan;
    ``lowest`` also refines around the lowest states, and finds it."""
    from artpose.model import Joint, JointType

    door = Joint("door", JointType.REVOLUTE, "a", "b", np.eye(4), np.array([0.0, 0.0, 1.0]), 0.0, 1.0)
    cost = lambda x: np.asarray(x) - 1.5 * np.exp(-((np.asarray(x) - 0.15) / 0.02) ** 2)  # noqa: E731
    states = np.linspace(0.0, 1.0, 11)
    assert refine_scan(door, states, cost(states), cost, minima=1)[0] == pytest.approx(0.0)
    found, value = refine_scan(door, states, cost(states), cost, minima=1, lowest=2)
    assert found == pytest.approx(0.15) and value < -1.3


def _procedural_render(tmp_path, category: str, draws_seed: int, view: int):
    """(model, q, rendering) of a procedural instance (seed 0): joint state and viewpoint number
    ``view`` of a generator seeded ``draws_seed``, rendered with the benchmark's noise (seed ``view``)."""
    from artpose.render import RaycastScene, RenderNoise, render, sample_viewpoint
    from artpose.shapes import make_instance

    make_instance(category, 0, tmp_path / category)
    model = load_model(tmp_path / category)
    rng = np.random.default_rng(draws_seed)
    for _ in range(view + 1):
        q = model.sample_configuration(rng)
        scene = RaycastScene(model, q)
        camera_T_base, _ = sample_viewpoint(rng, scene.centre_base, scene.diagonal)
    rendered = render(model, q, camera_T_base, rng=view, noise=RenderNoise.default(), max_points=2048, scene=scene)
    return model, q, rendered


def test_the_energy_solver_reaches_a_lower_basin_beside_its_first_search(tmp_path):
    """A dishwasher door (rendered with the benchmark's noise, root 4 deg off): the bounded search
    around the best grid state alone ends far from the truth in a basin of higher energy; the
    second, finer look finds the lower one, nearer the truth. It never ends at a higher energy."""
    from artpose.geometry import perturb_pose

    model, q, rendered = _procedural_render(tmp_path, "dishwasher", 1, 14)
    root = perturb_pose(rendered.ground_truth.camera_T_link[model.root_link], np.random.default_rng(14),
                        np.radians(4), 0.01 * model.diagonal)
    first = EnergySolver(refine_minima=0).solve(model, rendered.observation, root)
    second = EnergySolver().solve(model, rendered.observation, root)
    assert second.cost < first.cost - 1e-4
    errors = [abs(np.degrees(s.q[0] - q[0])) for s in (first, second)]
    assert errors[0] > 7.0 and errors[1] < 4.0, np.round(errors, 2)


def test_the_energy_solvers_second_look_also_searches_beside_its_lowest_states(tmp_path, monkeypatch):
    """The built-in test case oven_000_v01 with kiss-icp's root: the door's lower basin lies between two
    grid states on a slope, next to none of the scan's local minima; refining beside the lowest states
    finds it."""
    import artpose.kinematics.energy as energy_module
    from artpose.data import make_split
    from artpose.observation import GroundTruth, load_observation
    from artpose.registry import get_method
    from evaluation.protocols import Protocol

    make_split(tmp_path, categories=["oven"], instances=8, views=3, seed=0)
    model = load_model(tmp_path / "models" / "oven_000")
    truth = GroundTruth.load(tmp_path / "test" / "oven_000_v01.gt.json")
    seen = Protocol("refine", 30.0, 0.05, 0).prepare("oven_000_v01", load_observation(tmp_path / "test" / "oven_000_v01.npz"),
                                                     truth.camera_T_link[model.root_link], model.diagonal)
    door = model.movable_joints[0].name
    with_lowest = get_method("kiss-icp+energy").estimate(model, seen).joints[door]
    refine_scan = energy_module.refine_scan
    monkeypatch.setattr(energy_module, "refine_scan", lambda *a, **k: refine_scan(*a, **{**k, "lowest": 0}))
    minima_only = get_method("kiss-icp+energy").estimate(model, seen).joints[door]
    errors = [abs(np.degrees(value - truth.joints[door])) for value in (minima_only, with_lowest)]
    assert errors[0] > 4.0 and errors[1] < 1.5, np.round(errors, 2)


def test_free_space_visible_wants_a_facing_normal_and_nothing_observed_in_front():
    observed = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [0.1, 0.1, 1.0]])
    free_space = FreeSpace(observed, margin=0.01)
    points = np.array([[0.0, 0.0, 0.9],    # in front of an observed point, facing: visible
                       [0.0, 0.0, 1.2],    # behind one (a wall behind a panel): hidden
                       [0.0, 0.0, 0.9],    # in front, but its normal points away: hidden
                       [0.0, 0.0, 1.005]])  # on the observed surface (within the margin): visible
    normals = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    assert free_space.visible(points, normals).tolist() == [True, False, False, True]


def test_the_visible_only_energy_does_not_pull_a_drawer_out_by_its_hidden_box(tmp_path):
    """The paper's model-to-observed term counts the whole drawer box, most of it hidden behind the
    front panel and the body, so it prefers a drawer pulled out (here by centimetres, with the true
    root); counting only the model points the camera could see keeps it near the truth."""
    model, q, rendered = _procedural_render(tmp_path, "drawer", 3, 3)
    root = rendered.ground_truth.camera_T_link[model.root_link]
    paper = EnergySolver().solve(model, rendered.observation, root)
    visible = EnergySolver(visible_only=True).solve(model, rendered.observation, root)
    assert abs(paper.q[1] - q[1]) > 0.08 and abs(visible.q[1] - q[1]) < 0.03, (paper.q - q, visible.q - q)


def test_the_energy_solver_keeps_an_unseen_door_out_of_free_space(tmp_path):
    """The built-in test case washing_machine_000_v01 sees no point of the door: without
    free space the energy solver leaves it at its prior, the middle of the range, far off;
    free-space reasoning (states where the door would not hide observed points nor show against
    the background) brings it nearer the truth, as the GTSAM solver reasons."""
    from artpose.data import make_split
    from artpose.observation import GroundTruth, load_observation

    make_split(tmp_path, categories=["washing_machine"], instances=8, views=3, seed=0)
    model = load_model(tmp_path / "models" / "washing_machine_000")
    observation = load_observation(tmp_path / "test" / "washing_machine_000_v01.npz")
    truth = GroundTruth.load(tmp_path / "test" / "washing_machine_000_v01.gt.json")
    door = model.movable_joints[0]
    assert observation.labels.tolist().count(observation.link_names.index(door.child)) == 0
    root = truth.camera_T_link[model.root_link]
    errors = [abs(np.degrees(EnergySolver(free_space=fs).solve(model, observation, root).q[0] - truth.joints[door.name]))
              for fs in (False, True)]
    assert errors[0] > 30.0 and errors[1] < 15.0, np.round(errors, 1)


def test_bad_solver_option_is_an_artpose_error():
    with pytest.raises(ConfigError, match="point-to-plane"):
        GtsamJointSolver(residual="plane")


# ---------------------------------------------------------------- trees of other shapes
@pytest.fixture(scope="module")
def chain_model(tmp_path_factory):
    """A base, a lever on a continuous joint, a slider on the lever (prismatic): a chain whose
    continuous state is far from zero, so only a scan of the whole circle finds it."""
    folder = tmp_path_factory.mktemp("chain")
    (folder / "meshes").mkdir()
    trimesh.creation.box(bounds=[[-0.3, -0.3, -0.1], [0.3, 0.3, 0.0]]).export(folder / "meshes" / "base.obj")
    trimesh.creation.box(bounds=[[0.0, -0.04, 0.0], [0.4, 0.04, 0.05]]).export(folder / "meshes" / "lever.obj")
    trimesh.creation.box(bounds=[[-0.05, -0.05, 0.05], [0.05, 0.05, 0.15]]).export(folder / "meshes" / "slider.obj")
    (folder / "mobility.urdf").write_text(textwrap.dedent("""\
        <robot name="chain">
          <link name="base"><visual><geometry><mesh filename="meshes/base.obj"/></geometry></visual></link>
          <link name="lever"><visual><geometry><mesh filename="meshes/lever.obj"/></geometry></visual></link>
          <link name="slider"><visual><geometry><mesh filename="meshes/slider.obj"/></geometry></visual></link>
          <joint name="spin" type="continuous"><parent link="base"/><child link="lever"/>
            <origin xyz="0 0 0"/><axis xyz="0 0 1"/></joint>
          <joint name="slide" type="prismatic"><parent link="lever"/><child link="slider"/>
            <origin xyz="0.1 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.25"/></joint>
        </robot>"""))
    return load_model(folder)


def test_chain_with_a_continuous_joint(chain_model):
    q = np.array([2.6, 0.17])
    camera_T_base = make_pose(axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(-120)), [0, 0, 1.5])
    obs, truth = synthetic_observation(chain_model, q, seed=0, camera_T_base=camera_T_base,
                                       init_error=(np.radians(10), 0.02))
    solution = GtsamJointSolver().solve(chain_model, obs, obs.init_root_pose)
    assert abs(np.degrees((solution.q[0] - q[0] + np.pi) % (2 * np.pi) - np.pi)) < 1.5
    assert abs(solution.q[1] - q[1]) < 0.01 * chain_model.diagonal
    assert -np.pi <= solution.q[0] < np.pi


@pytest.mark.parametrize("category, q", [("eyeglasses", [0.3, 1.2]), ("drawer", [0.05, 0.2, 0.12])])
def test_procedural_trees_two_children_and_three_prismatic(tmp_path, category, q):
    from artpose.shapes import make_instance

    model = load_model(make_instance(category, 0, tmp_path / category))
    q = np.clip(np.array(q), model.joint_ranges()[:, 0], model.joint_ranges()[:, 1])
    camera_T_base = make_pose(axis_angle_matrix(np.array([0.0, 1.0, 0.0]), np.radians(-90)) @
                              axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(-30)),
                              [0, 0, 2.0 * model.diagonal])
    obs, truth = synthetic_observation(model, q, seed=0, camera_T_base=camera_T_base, n_per_part=400,
                                       init_error=(np.radians(10), 0.02))
    solution = GtsamJointSolver().solve(model, obs, obs.init_root_pose)
    for joint, estimate, true in zip(model.movable_joints, solution.q, q):
        if joint.is_angular:
            assert abs(np.degrees(estimate - true)) < 1.5, joint.name
        else:
            assert abs(estimate - true) < 0.01 * model.diagonal, joint.name


def test_association_prefers_a_facing_point_and_marks_a_match_without_one_as_far():
    """Among the k nearest model points the first that faces the camera wins; when none faces it,
    the k-th nearest does, so its distance marks the match as doubtful."""
    from artpose.geometry import NearestNeighbours
    from artpose.kinematics.association import associate

    points = np.array([[float(i), 0.0, 0.0] for i in range(6)])
    camera = np.array([0.0, 0.0, 10.0])
    observed = np.array([[0.1, 0.0, 0.0]])
    away = np.tile([0.0, 0.0, -1.0], (6, 1))
    dist, idx = associate(NearestNeighbours(points), away, observed, camera, k=6)
    assert idx.tolist() == [5] and dist == pytest.approx([4.9])
    dist, idx = associate(NearestNeighbours(points), away, observed, camera, k=3)
    assert idx.tolist() == [2] and dist == pytest.approx([1.9])
    some = away.copy()
    some[2] = [0.0, 0.0, 1.0]  # the third nearest faces the camera
    dist, idx = associate(NearestNeighbours(points), some, observed, camera, k=6)
    assert idx.tolist() == [2] and dist == pytest.approx([1.9])


def test_association_equals_the_rule_over_the_k_nearest_on_a_random_surface():
    """The nearest point where it faces the camera, else the first facing one of the k nearest, else
    the k-th: the same matches as taking the k nearest of every point (only the points whose nearest
    faces away are looked up again)."""
    from artpose.geometry import NearestNeighbours
    from artpose.kinematics.association import associate

    rng = np.random.default_rng(5)
    points = rng.normal(size=(600, 3))
    normals = rng.normal(size=(600, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    observed = points[rng.integers(0, 600, 300)] + 0.05 * rng.normal(size=(300, 3))
    camera = np.array([0.3, -0.2, 6.0])
    tree = NearestNeighbours(points)
    for k in (1, 3, 6):
        dist_k, idx_k = tree.tree.query(observed, k=k)
        dist_k, idx_k = dist_k.reshape(len(observed), k), idx_k.reshape(len(observed), k)
        facing = np.einsum("mki,mki->mk", normals[idx_k], camera - points[idx_k]) > 0
        first = np.where(facing.any(axis=1), np.argmax(facing, axis=1), k - 1)
        rows = np.arange(len(observed))
        dist, idx = associate(tree, normals, observed, camera, k)
        np.testing.assert_array_equal(idx, idx_k[rows, first])
        np.testing.assert_array_equal(dist, dist_k[rows, first])
        if k > 1:
            assert 0 < np.count_nonzero(first) < len(observed)  # both branches taken


def test_relabelling_hands_points_to_the_part_they_lie_on(quirks_model, monkeypatch):
    """Door points labelled as the body join the door; the box test that skips the parts too far
    to be nearer gives the same groups and matches as querying every part (an unbounded box)."""
    from artpose.geometry import NearestNeighbours
    from artpose.kinematics.association import associate_all

    solver = GtsamJointSolver()
    samples = part_samples(quirks_model, solver.model_points, solver.seed)
    tree = KinematicTree(quirks_model)
    camera_T_root = make_pose(np.eye(3), np.array([0.0, 0.0, 2.0]))
    camera_T_part, _ = tree.poses(camera_T_root, Q_QUIRKS)
    rng = np.random.default_rng(2)

    def on(part, count):
        x = samples.points[part][rng.choice(len(samples.points[part]), count, replace=False)]
        return x @ camera_T_part[part][:3, :3].T + camera_T_part[part][:3, 3] + 0.002 * rng.normal(size=(count, 3))

    door = on(1, 20)
    used = [np.concatenate([on(0, 60), door]), on(1, 60), np.zeros((0, 3)), on(3, 30)]
    groups, matches = associate_all(samples, used, camera_T_part, quirks_model.diagonal, solver.relabel_margin,
                                    solver.association_k)
    assert {tuple(p) for p in groups[1]} >= {tuple(p) for p in door}
    assert sum(len(g) for g in groups) == 170
    everywhere = (np.full(3, -np.inf), np.full(3, np.inf))
    monkeypatch.setattr(NearestNeighbours, "bounds", property(lambda self: everywhere))
    groups_all, matches_all = associate_all(samples, used, camera_T_part, quirks_model.diagonal,
                                            solver.relabel_margin, solver.association_k)
    for a, b in zip(groups, groups_all):
        np.testing.assert_array_equal(a, b)
    assert [m[0] for m in matches] == [m[0] for m in matches_all]
    for (_, idx, dist), (_, idx_all, dist_all) in zip(matches, matches_all):
        np.testing.assert_array_equal(idx, idx_all)
        np.testing.assert_array_equal(dist, dist_all)


def test_truncated_scan_distances_equal_the_truncated_nearest_distances():
    """Points farther than the truncation from the model's box are not looked up; the costs are the
    same as truncating every nearest distance."""
    from artpose.geometry import NearestNeighbours
    from artpose.kinematics.scan import _truncated_distances

    rng = np.random.default_rng(4)
    tree = NearestNeighbours(rng.uniform(-1, 1, size=(500, 3)) * [1.0, 0.5, 0.1])
    points = rng.uniform(-2, 2, size=(2000, 3))
    nearest = tree.query(points)[0]
    for truncate in (0.05, 0.3, 1.0):
        assert 0 < np.count_nonzero(nearest < truncate) < len(points)
        np.testing.assert_array_equal(_truncated_distances(tree, points, truncate), np.minimum(nearest, truncate))
    np.testing.assert_array_equal(_truncated_distances(tree, points, np.inf), nearest)


def test_initial_states_clip_bounded_joints_and_wrap_continuous_ones(quirks_model):
    from artpose.kinematics.states import initial_states

    model = quirks_model
    kinds = [j.bounded for j in model.movable_joints]
    assert kinds == [True, True, False]  # door, helper, knob (continuous)
    q = initial_states(model, np.array([3.0, 0.5, 7.0]))
    assert q[0] == model.movable_joints[0].range[1] and q[1] == model.movable_joints[1].range[1]
    assert q[2] == pytest.approx(7.0 - 2 * np.pi)


def test_joint_scans_respect_the_kind_of_joint():
    """A continuous joint scans its circle and centres an allowed arc across +-pi on pi; an
    unlimited prismatic joint (built in code) scans its range in metres; one state is the prior."""
    from artpose.model import Joint, JointType

    z = np.array([0.0, 0.0, 1.0])
    knob = Joint("knob", JointType.CONTINUOUS, "a", "b", np.eye(4), z)
    states = joint_candidates(knob, 72)
    off_pi = np.abs(np.angle(np.exp(1j * (states - np.pi))))
    allowed = np.where(off_pi < 0.6, 0.0, 1.0)
    assert abs(abs(feasible_state(states, allowed, circular=True)) - np.pi) < 1e-9
    slide = Joint("slide", JointType.PRISMATIC, "a", "b", np.eye(4), z, -0.05, 0.3)
    np.testing.assert_allclose(joint_candidates(slide, 5)[[0, -1]], [-0.05, 0.3])
    door = Joint("door", JointType.REVOLUTE, "a", "b", np.eye(4), z, 0.0, 1.2)
    np.testing.assert_allclose(joint_candidates(door, 1), [0.6])
    np.testing.assert_allclose(joint_candidates(knob, 1), [0.0])


def test_the_energy_solver_does_not_load_gtsam():
    import subprocess
    import sys

    code = "import sys; from artpose.kinematics import EnergySolver; EnergySolver(); print('gtsam' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
