"""The keypoint (OMAD-style) row: torch forward kinematics against artpose's numpy FK, refine-mode
recovery of a known configuration, global mode's contract, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from artpose.errors import ConfigError, ObservationError
from artpose.geometry import is_rigid, make_pose, perturb_pose, rotation_error_deg, rotvec_to_matrix
from artpose.observation import Observation
from baselines.dense_features import farthest_point_sampling, synthetic_observation
from baselines.keypoint import KeypointConfig, KeypointEstimator
from baselines.keypoint_starts import cube_rotations
from baselines.torch_kinematics import TorchKinematics, rotvec_to_matrix_torch

FAST = dict(keypoints_per_part=24, chamfer_points=300, screen_iterations=12, screen_keep=6, screen2_steps=15,
            keep=2, steps=60, polish_rounds=2, points_per_part=600)


@pytest.fixture(scope="module")
def laptop(tmp_path_factory):
    from artpose.shapes import make_instance
    from artpose.urdf import load_model

    return load_model(make_instance("laptop", 0, tmp_path_factory.mktemp("laptop")))


def test_rotvec_to_matrix_torch_matches_scipy_and_is_smooth_at_zero():
    rotvecs = np.concatenate([np.random.default_rng(0).normal(size=(20, 3)), np.zeros((1, 3)), [[1e-7, 0, 0]]])
    ours = rotvec_to_matrix_torch(torch.as_tensor(rotvecs, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(ours, Rotation.from_rotvec(rotvecs).as_matrix(), atol=1e-12)
    zero = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    rotvec_to_matrix_torch(zero)[0, 1].backward()
    assert torch.all(torch.isfinite(zero.grad)) and zero.grad[2].item() == pytest.approx(-1.0)


def test_torch_fk_matches_numpy_fk(quirks_model):
    """Fixed root joint with rpy, prismatic + continuous through a helper link, revolute."""
    rng = np.random.default_rng(1)
    kin = TorchKinematics(quirks_model)
    qs = np.stack([quirks_model.sample_configuration(rng) for _ in range(5)])
    roots = np.stack([make_pose(rotvec_to_matrix(rng.normal(size=3)), rng.normal(size=3)) for _ in range(5)])
    links = kin.link_poses(torch.as_tensor(roots), torch.as_tensor(qs)).numpy()
    for b in range(5):
        base_T = quirks_model.forward_kinematics(qs[b])
        for i, name in enumerate(quirks_model.link_names):
            np.testing.assert_allclose(links[b, i], roots[b] @ base_T[name], atol=1e-10)


def test_torch_fk_gradient_matches_finite_differences(quirks_model):
    kin = TorchKinematics(quirks_model)
    q = torch.tensor([[0.4, 0.004, 0.7]], dtype=torch.float64, requires_grad=True)
    root = torch.eye(4, dtype=torch.float64)[None]
    assert torch.autograd.gradcheck(lambda x: kin.part_poses(root, x), (q,))


def test_cube_rotations_are_the_24_proper_ones():
    rotations = cube_rotations()
    assert rotations.shape == (24, 3, 3)
    assert np.allclose(np.linalg.det(rotations), 1.0)
    assert len({tuple(np.round(r.ravel()).astype(int)) for r in rotations}) == 24


def test_farthest_point_sampling_spreads_points():
    points = np.random.default_rng(0).random((300, 3))
    chosen = farthest_point_sampling(points, 10, seed=0)
    assert len(set(chosen.tolist())) == 10
    spread = np.min([np.linalg.norm(points[a] - points[b]) for i, a in enumerate(chosen) for b in chosen[i + 1:]])
    random_pick = points[:10]
    random_spread = np.min([np.linalg.norm(a - b) for i, a in enumerate(random_pick) for b in random_pick[i + 1:]])
    assert spread > random_spread


def _view(model, q, seed, init_error=None):
    rng = np.random.default_rng(seed)
    camera_T_base = make_pose(rotvec_to_matrix(np.array([-2.0, 0.3, 0.5])), np.array([0.0, 0.0, 2.5 * model.diagonal]))
    init = None
    if init_error is not None:
        init = perturb_pose(camera_T_base, rng, np.radians(init_error[0]), init_error[1] * model.diagonal)
    return synthetic_observation(model, q, camera_T_base, 900, 0.002 * model.diagonal, seed, init), camera_T_base


def test_refine_mode_recovers_a_known_configuration(laptop):
    lo, hi = laptop.joint_ranges()[0]
    q = np.array([lo + 0.6 * (hi - lo)])
    observation, camera_T_base = _view(laptop, q, seed=3, init_error=(25.0, 0.05))
    estimate = KeypointEstimator(**FAST).estimate(laptop, observation)
    truth = {n: camera_T_base @ T for n, T in laptop.forward_kinematics(q).items()}
    for part in laptop.parts:
        link = part.frame_link
        assert rotation_error_deg(estimate.camera_T_link[link], truth[link]) < 5.0, link
        assert np.linalg.norm(estimate.camera_T_link[link][:3, 3] - truth[link][:3, 3]) < 0.04 * laptop.diagonal
    assert abs(laptop.configuration(estimate.joints)[0] - q[0]) < np.radians(6.0)


def test_global_mode_returns_rigid_poses_and_states_within_limits(laptop):
    observation, _ = _view(laptop, laptop.joint_ranges().mean(axis=1), seed=4)
    estimate = KeypointEstimator(**FAST).estimate(laptop, observation)
    assert set(estimate.camera_T_link) == set(laptop.link_names)
    assert all(is_rigid(T, 1e-6) for T in estimate.camera_T_link.values())
    values = laptop.configuration(estimate.joints)
    ranges = laptop.joint_ranges()
    assert np.all(values >= ranges[:, 0] - 1e-9) and np.all(values <= ranges[:, 1] + 1e-9)
    assert estimate.extras["restarts"] >= 24
    again = KeypointEstimator(**FAST).estimate(laptop, observation)
    np.testing.assert_allclose(again.camera_T_link[laptop.root_link], estimate.camera_T_link[laptop.root_link])


def test_continuous_joint_state_is_wrapped(quirks_model):
    observation, _ = _view(quirks_model, np.array([0.5, 0.005, 2.0]), seed=5, init_error=(10.0, 0.02))
    estimate = KeypointEstimator(**FAST).estimate(quirks_model, observation)
    assert -np.pi <= estimate.joints["joint_2"] <= np.pi
    assert "link_1_helper" in estimate.unobserved_parts


def test_bad_input_raises(quirks_model):
    points = np.random.default_rng(0).normal(size=(40, 3)) + [0, 0, 3]
    with pytest.raises(ObservationError, match="part with geometry"):
        KeypointEstimator(**FAST).estimate(quirks_model, Observation(points, np.zeros(40, dtype=int), ["link_1_helper"]))
    with pytest.raises(ObservationError, match="expected links of the model"):
        KeypointEstimator(**FAST).estimate(quirks_model, Observation(points, np.zeros(40, dtype=int), ["nope"]))
    with pytest.raises(ConfigError):
        KeypointConfig(keep=0)
    with pytest.raises(ConfigError):
        KeypointEstimator(lr=-1.0)
    with pytest.raises(ConfigError, match="unknown options"):
        KeypointEstimator(no_such_option=1)


def test_building_the_method_pays_torchs_optimiser_imports_not_the_first_estimate():
    """A process's first torch optimiser imports torch._dynamo, which takes a while: the constructor does it, so
    the estimate contract's time_s (imports excluded) holds for the first estimate too."""
    import subprocess
    import sys

    code = ("import sys; from baselines.keypoint import KeypointEstimator; before = 'torch._dynamo' in sys.modules; "
            "KeypointEstimator(); print(before, 'torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "True"]
