"""The dense (A-NCSH-style) row: joint states from relative poses, refine-mode recovery of a known
configuration, global mode's contract, bad input."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from artpose.errors import ArtposeError, ConfigError, ObservationError
from artpose.geometry import is_rigid, make_pose, perturb_pose, rotation_error_deg, rotvec_to_matrix
from artpose.model import Joint, JointType
from artpose.observation import Observation
from baselines.dense import DenseConfig, DenseEstimator
from baselines.kinematic_fit import joint_state_from_relative_pose
from baselines.dense_features import feature_matches, kabsch, synthetic_observation

FAST = dict(points_per_part=600, ransac_iterations=3000, joint_grid=12, refine_rounds=4, max_points=500)


@pytest.fixture(scope="module")
def eyeglasses(tmp_path_factory):
    from artpose.shapes import make_instance
    from artpose.urdf import load_model

    return load_model(make_instance("eyeglasses", 0, tmp_path_factory.mktemp("eyeglasses")))


def _view(model, q, seed=0, init_error=None, n=900):
    rng = np.random.default_rng(seed)
    camera_T_base = make_pose(rotvec_to_matrix(np.array([2.0, 0.1, 0.2]) + 0.1 * rng.normal(size=3)),
                              np.array([0.0, 0.0, 2.5 * model.diagonal]))
    init = None
    if init_error is not None:
        init = perturb_pose(camera_T_base, rng, np.radians(init_error[0]), init_error[1] * model.diagonal)
    return synthetic_observation(model, q, camera_T_base, n, 0.002 * model.diagonal, seed, init), camera_T_base


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 0.1),
       st.floats(-3.0, 3.0), st.sampled_from(["revolute", "continuous", "prismatic"]))
def test_joint_state_from_relative_pose_round_trip(axis, value, kind):
    lower, upper = (-3.1, 3.1) if kind != "prismatic" else (-3.0, 3.0)
    joint = Joint("j", JointType(kind), "a", "b", np.eye(4), _unit(axis),
                  None if kind == "continuous" else lower, None if kind == "continuous" else upper)
    assert joint_state_from_relative_pose(joint, joint.motion(value)) == pytest.approx(value, abs=1e-9)


@pytest.mark.parametrize("limits, value, expected", [((0.0, 5.0), 4.0, 4.0), ((-4.0, -3.5), -3.8, -3.8),
                                                     ((0.0, 1.5), 1.2, 1.2), ((0.0, 1.5), -3.0, 1.5),
                                                     ((0.0, 1.5), -0.3, 0.0)])
def test_revolute_states_are_read_modulo_a_turn_within_limits_beyond_pi(limits, value, expected):
    """The measured angle's turn inside the limits, else the limit nearer on the circle (-3.0 rad
    is 1.78 rad from 1.5 the short way round, 3.0 from 0)."""
    joint = Joint("j", JointType.REVOLUTE, "a", "b", np.eye(4), np.array([0.0, 0.0, 1.0]), *limits)
    assert joint_state_from_relative_pose(joint, joint.motion(value)) == pytest.approx(expected, abs=1e-9)


def test_fixed_options_and_seeds_of_the_registered_rows():
    from artpose.registry import get_method

    with pytest.raises(ConfigError, match="'name' is set by the method"):
        get_method("icp[name=x]")
    with pytest.raises(ConfigError, match="unknown 'solver'"):  # dense+gtsam and dense+lsq are two presets
        get_method("dense[solver=lsq]")
    fpfh = get_method("fpfh-ransac+icp", seed=7)
    assert fpfh.root_registrar.global_registrar.seed == 7 and fpfh.child_solver.seed == 7
    with pytest.raises(ConfigError, match="reassign_every"):
        get_method("keypoint", reassign_every=0)


def test_joint_state_clips_to_limits_and_ignores_off_axis_motion():
    joint = Joint("j", JointType.REVOLUTE, "a", "b", np.eye(4), np.array([0.0, 0.0, 1.0]), 0.0, 1.0)
    assert joint_state_from_relative_pose(joint, joint.motion(1.4)) == pytest.approx(1.0)
    tilted = make_pose(rotvec_to_matrix(np.array([0.05, 0.0, 0.6])), np.array([0.1, 0.0, 0.0]))
    assert joint_state_from_relative_pose(joint, tilted) == pytest.approx(0.6, abs=0.01)


def test_kabsch_recovers_a_rigid_motion():
    rng = np.random.default_rng(3)
    source = rng.normal(size=(20, 3))
    pose = make_pose(rotvec_to_matrix(np.array([0.3, -1.0, 2.0])), np.array([0.5, -0.2, 1.0]))
    target = source @ pose[:3, :3].T + pose[:3, 3]
    np.testing.assert_allclose(kabsch(source, target), pose, atol=1e-9)


def test_feature_matches_mutual_is_a_subset():
    rng = np.random.default_rng(0)
    a, b = rng.random((30, 33)), rng.random((25, 33))
    both = {tuple(m) for m in feature_matches(a, b)}
    mutual = {tuple(m) for m in feature_matches(a, b, mutual_only=True)}
    assert mutual and mutual <= both and len(both) >= max(len(a), len(b))


def test_refine_mode_recovers_a_known_configuration(eyeglasses):
    q = np.array([0.5, -0.3]) if eyeglasses.num_joints == 2 else eyeglasses.sample_configuration(np.random.default_rng(1))
    q = np.clip(q, eyeglasses.joint_ranges()[:, 0], eyeglasses.joint_ranges()[:, 1])
    observation, camera_T_base = _view(eyeglasses, q, seed=1, init_error=(25.0, 0.05))
    estimate = DenseEstimator(**FAST).estimate(eyeglasses, observation)
    truth = {n: camera_T_base @ T for n, T in eyeglasses.forward_kinematics(q).items()}
    for part in eyeglasses.parts:
        link = part.frame_link
        assert rotation_error_deg(estimate.camera_T_link[link], truth[link]) < 4.0, link
        assert np.linalg.norm(estimate.camera_T_link[link][:3, 3] - truth[link][:3, 3]) < 0.03 * eyeglasses.diagonal
    np.testing.assert_allclose(eyeglasses.configuration(estimate.joints), q, atol=0.08)


def test_global_mode_returns_rigid_poses_and_states_within_limits(eyeglasses):
    q = np.clip(np.array([0.4, 0.2]), eyeglasses.joint_ranges()[:, 0], eyeglasses.joint_ranges()[:, 1])
    observation, _ = _view(eyeglasses, q, seed=2)
    estimate = DenseEstimator(**FAST).estimate(eyeglasses, observation)
    assert set(estimate.camera_T_link) == set(eyeglasses.link_names)
    assert all(is_rigid(T, 1e-6) for T in estimate.camera_T_link.values())
    values = eyeglasses.configuration(estimate.joints)
    ranges = eyeglasses.joint_ranges()
    assert np.all(values >= ranges[:, 0] - 1e-9) and np.all(values <= ranges[:, 1] + 1e-9)
    # the same seed gives the same answer
    again = DenseEstimator(**FAST).estimate(eyeglasses, observation)
    np.testing.assert_allclose(again.camera_T_link[eyeglasses.root_link], estimate.camera_T_link[eyeglasses.root_link])


def test_quirks_model_unseen_and_geometry_less_parts(quirks_model):
    q = np.array([0.6, 0.005, 0.3])
    observation, _ = _view(quirks_model, q, seed=4, init_error=(10.0, 0.02), n=600)
    estimate = DenseEstimator(**FAST).estimate(quirks_model, observation)
    assert set(estimate.joints) == set(quirks_model.joint_names)
    assert "link_1_helper" in estimate.unobserved_parts  # a helper link has no points, ever
    assert all(is_rigid(T, 1e-6) for T in estimate.camera_T_link.values())


def test_bad_input_raises(quirks_model):
    points = np.random.default_rng(0).normal(size=(50, 3)) + [0, 0, 3]
    estimator = DenseEstimator(**FAST)
    with pytest.raises(ObservationError, match="expected links of the model"):
        estimator.estimate(quirks_model, Observation(points, np.zeros(50, dtype=int), ["no_such_link"]))
    with pytest.raises(ObservationError, match="part with geometry"):
        estimator.estimate(quirks_model, Observation(points, np.zeros(50, dtype=int), ["link_1_helper"]))
    with pytest.raises(ConfigError):
        DenseConfig(joint_grid=1)
    with pytest.raises(ArtposeError):
        DenseEstimator(ransac_confidence=2.0)


def test_registered_rows():
    from artpose.registry import method_spec
    from baselines.dense import register_dense_keypoint

    register_dense_keypoint()
    spec = method_spec("dense")
    assert spec.global_mode and spec.family == "dense"
    assert isinstance(spec.factory(), DenseEstimator) and spec.factory().child_solver is not None
    assert method_spec("dense+lsq").factory().child_solver is None
    assert method_spec("keypoint").family == "keypoint"
    with pytest.raises(ConfigError):
        method_spec("dense+lsq").factory(no_such_option=3)
