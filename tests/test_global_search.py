"""The global search (search+icp+gtsam): a pose from no init, the up mode's smaller search, the
hypotheses in OUT.json best first, and a truly symmetric observation flagged ambiguous."""
from __future__ import annotations

import numpy as np
import pytest

from artpose.errors import ConfigError
from artpose.geometry import axis_angle_matrix, rotation_error_deg
from artpose.pipeline import Estimate
from artpose.registry import get_method
from baselines.configs import SearchConfig
from baselines.global_search import up_rotations
from kinematics_helpers import synthetic_observation

CUBE_URDF = """<?xml version="1.0"?>
<robot name="cube"><link name="base"><visual><geometry><box size="0.3 0.3 0.3"/></geometry></visual></link></robot>"""


@pytest.fixture(scope="module")
def oven(tmp_path_factory):
    from artpose.shapes import make_instance
    from artpose.urdf import load_model

    return load_model(make_instance("oven", 0, tmp_path_factory.mktemp("oven")))


@pytest.fixture(scope="module")
def search():
    return get_method("search+icp+gtsam")


@pytest.fixture(scope="module")
def oven_view(oven):
    q = np.array([0.6 * j.range[1] for j in oven.movable_joints])  # the door well open
    observation, truth = synthetic_observation(oven, q, seed=3, n_per_part=500)
    observation.init_root_pose = None  # the global mode
    return observation, truth.camera_T_link[oven.root_link]


def _root_error_deg(model, estimate, camera_T_root):
    return float(rotation_error_deg(estimate.camera_T_link[model.root_link], camera_T_root))


def test_search_finds_the_pose_without_an_init(oven, search, oven_view):
    observation, camera_T_root = oven_view
    assert observation.init_root_pose is None
    estimate = search.estimate(oven, observation)
    assert _root_error_deg(oven, estimate, camera_T_root) < 5.0
    shift = np.linalg.norm(estimate.camera_T_link[oven.root_link][:3, 3] - camera_T_root[:3, 3])
    assert shift < 0.05 * oven.diagonal
    assert estimate.extras["search"]["mode"] == "icosahedral-2"


def test_up_restricts_the_search_to_turns_about_it(oven, search, oven_view):
    observation, camera_T_root = oven_view
    free = search.estimate(oven, observation).extras["search"]["starts"]
    observation.up = camera_T_root[:3, :3] @ np.array([0.0, 0.0, 1.0])
    try:
        estimate = search.estimate(oven, observation)
    finally:
        del observation.up
    assert estimate.extras["search"]["mode"] == "up"
    assert estimate.extras["search"]["starts"] == 12 * 2 < free  # 12 turns, 2 depths
    assert _root_error_deg(oven, estimate, camera_T_root) < 5.0


def test_an_init_is_one_more_hypothesis(oven, search, oven_view):
    observation, camera_T_root = oven_view
    near, far = camera_T_root.copy(), camera_T_root.copy()
    near[:3, :3] = axis_angle_matrix(np.array([0.0, 1.0, 0.0]), np.radians(10.0)) @ camera_T_root[:3, :3]
    far[:3, :3] = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.radians(100.0)) @ camera_T_root[:3, :3]
    try:
        for init in (near, far):
            observation.init_root_pose = init
            estimate = search.estimate(oven, observation)
            assert _root_error_deg(oven, estimate, camera_T_root) < 5.0
            assert sum(h["from_init"] for h in estimate.hypotheses) <= 1
    finally:
        observation.init_root_pose = None


def test_up_rotations_carry_the_model_up_onto_the_up():
    up = np.array([0.3, -0.9, 0.1]) / np.linalg.norm([0.3, -0.9, 0.1])
    rotations = up_rotations(up, np.array([0.0, 0.0, 1.0]), 8, tilt_deg=5.0, tilts=3)
    assert rotations.shape == (8 * 4, 3, 3)
    tilt = np.degrees(np.arccos(np.clip(rotations @ np.array([0.0, 0.0, 1.0]) @ up, -1, 1)))
    np.testing.assert_allclose(tilt[:8], 0.0, atol=1e-6)
    np.testing.assert_allclose(tilt[8:], 5.0, atol=1e-6)


def test_hypotheses_go_to_out_json_best_first(oven, search, oven_view):
    observation, _ = oven_view
    estimate = search.estimate(oven, observation)
    data = estimate.to_json()
    hypotheses = data["hypotheses"]
    assert len(hypotheses) >= 2 and isinstance(data["ambiguous"], bool)
    np.testing.assert_allclose(hypotheses[0]["camera_T_root"], estimate.camera_T_link[oven.root_link], atol=1e-9)
    refined = [h["cost"] for h in hypotheses if h["refined"]]
    assert refined == sorted(refined) and hypotheses[0]["refined"] and not hypotheses[0]["from_init"]
    back = Estimate.from_json(data)
    assert back.hypotheses == hypotheses and back.ambiguous == data["ambiguous"]
    plain = Estimate("m", estimate.camera_T_link, estimate.joints).to_json()
    assert "hypotheses" not in plain and "ambiguous" not in plain


def test_a_symmetric_observation_is_ambiguous(tmp_path, search):
    from artpose.urdf import load_model

    (tmp_path / "mobility.urdf").write_text(CUBE_URDF)
    cube = load_model(tmp_path)
    observation, _ = synthetic_observation(cube, np.zeros(0), seed=1, n_per_part=800)
    observation.init_root_pose = None
    estimate = search.estimate(cube, observation)
    assert estimate.ambiguous is True
    first, second = (np.asarray(h["camera_T_root"]) for h in estimate.hypotheses[:2])
    assert rotation_error_deg(first, second) > 15.0


def test_a_bad_up_is_refused(oven, search, oven_view):
    from artpose.errors import ObservationError

    observation, _ = oven_view
    observation.up = np.zeros(3)
    try:
        with pytest.raises(ObservationError, match="up"):
            search.estimate(oven, observation)
    finally:
        del observation.up


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="rotations"):
        SearchConfig(rotations="dodecahedral")
    with pytest.raises(ConfigError, match="depths"):
        SearchConfig(depths=())
    with pytest.raises(ConfigError, match="refine"):
        get_method("search+icp+gtsam", **{"refine": "keypoint"})
