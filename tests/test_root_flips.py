"""Half-turned root candidates of the GTSAM joint solve on a near-symmetric body: a camera-like box
with a lens on its front face only and a dial on top, rendered, with starts within 30 degrees."""
from __future__ import annotations

import numpy as np
import pytest

from artpose.geometry import perturb_pose, rotation_angle
from artpose.kinematics.gtsam_solver import GtsamJointSolver
from artpose.render import RenderNoise, render, sample_viewpoint


@pytest.fixture(scope="module")
def camera_model(tmp_path_factory):
    from artpose.shapes.primitives import box, cylinder, merge
    from artpose.shapes.writer import JointSpec, ObjectSpec, PartSpec, write_instance
    from artpose.urdf import load_model

    body = merge(box((-0.03, -0.06, 0.0), (0.03, 0.06, 0.08)), cylinder((0.037, 0.02, 0.04), 0.012, 0.014, axis="x"))
    dial = box((-0.012, -0.045, 0.08), (0.012, -0.025, 0.086))
    spec = ObjectSpec("camera", PartSpec("body", [("body", body)]),
                      [PartSpec("dial", [("dial", dial)], JointSpec("continuous", (0.0, -0.035, 0.08), (0, 0, 1)))])
    return load_model(write_instance(spec, 0, tmp_path_factory.mktemp("camera") / "camera"))


def _refine_case(model, seed):
    """(observation, true camera_T_root, its init: a start within 30 degrees and 3 % of the diagonal)."""
    rng = np.random.default_rng(seed)
    camera_T_base, _ = sample_viewpoint(rng, np.array([0.0, 0.0, 0.04]), model.diagonal)
    q = np.array([rng.uniform(-np.pi, np.pi)])
    rendered = render(model, q, camera_T_base, rng=rng, noise=RenderNoise.default())
    truth = rendered.ground_truth.camera_T_link[model.root_link]
    start = perturb_pose(truth, rng, np.radians(30), 0.03 * model.diagonal)
    rendered.observation.init_root_pose = start
    return rendered.observation, truth, start


def test_a_start_within_30_degrees_of_a_near_symmetric_box_is_not_flipped(camera_model):
    """In seeds 1, 2 and 6 half-turns scan better than the start (the lens is the only cue and the
    start is up to 30 degrees off), so the best scans, which alone would get rounds, are all
    half-turns: the start (the init) joins them and a half-turn must beat its solved fit."""
    solver = GtsamJointSolver()
    errors, traps = [], 0
    for seed in range(8):
        obs, truth, start = _refine_case(camera_model, seed)
        solution = solver.solve(camera_model, obs, start)
        errors.append(float(np.degrees(rotation_angle(truth[:3, :3].T @ solution.camera_T_root[:3, :3]))))
        costs = solution.extras["candidate_costs_m"]
        assert solution.extras["root_candidates"] == 4  # the start and its three half-turns
        order = np.argsort(costs, kind="stable")[: solver.max_contenders]
        best_scans = [i for i in order if costs[i] <= solver.ambiguity * costs[order[0]]]
        if 0 not in best_scans:  # only half-turns among the best scans: the start joins them
            traps += 1
            assert solution.extras["solved_candidates"] == len(best_scans) + 1
            assert solution.extras["chosen_candidate"] == 0
    assert traps >= 2, traps
    assert max(errors) < 3.0, np.round(errors, 2)


def test_a_half_turn_wins_only_by_the_margin():
    """Results are (whole-object cost in metres, candidate index, camera_T_root); the init is the
    identity and candidate 1 ended turned half round about z from it."""
    from artpose.geometry import axis_angle_matrix, make_pose

    solver = GtsamJointSolver(flip_margin=0.2, flip_floor=0.001)
    init = np.eye(4)
    turned = make_pose(axis_angle_matrix(np.array([0.0, 0.0, 1.0]), np.pi), np.zeros(3))
    given = (0.004, 0, init)

    def pick(flip_cost, solver=solver, root=turned):
        return solver._pick([given, (flip_cost, 1, root)], init, diagonal=1.0)[1]

    assert pick(0.0035) == 0  # better, but by less than 20 % of the given cost
    assert pick(0.0031) == 0  # 22 % better, but by less than the floor of 0.001 of the diagonal
    assert pick(0.0029) == 1  # better by both
    assert pick(0.0035, root=make_pose(np.eye(3), np.ones(3))) == 1  # ended near the init: no margin
    assert solver._pick([given, (0.0035, 1, turned)], None, 1.0)[1] == 1  # no init: no margin
    assert solver._pick([(0.001, 1, turned)], init, 1.0)[1] == 1  # nothing near the init to beat
    assert pick(0.0039, solver=GtsamJointSolver(flip_margin=0.0, flip_floor=0.0)) == 1
