from __future__ import annotations

import numpy as np
import pytest

from artpose.errors import RegistrationError
from artpose.geometry import NearestNeighbours, make_pose, rotvec_to_matrix, transform_points
from artpose.registration import GlobalThenLocal, RegistrationResult, alignment_scores, check_clouds


class FixedPose:
    """A registrar that answers a fixed pose (or its init) and scores it honestly."""

    def __init__(self, name, pose=None, needs_init=False):
        self.name, self.pose, self.needs_init = name, pose, needs_init
        self.calls = []

    def register(self, source, target, init=None):
        pose = self.pose if self.pose is not None else init
        self.calls.append(pose)
        chamfer, rmse, fitness = alignment_scores(NearestNeighbours(source), target, pose, 0.05)
        return RegistrationResult(pose, True, 1, chamfer, rmse, fitness, 0.0)


@pytest.fixture()
def pair():
    rng = np.random.default_rng(0)
    source = rng.uniform(-0.1, 0.1, size=(400, 3)) * [1.0, 0.5, 0.2]
    truth = make_pose(rotvec_to_matrix(np.array([0.1, 0.2, -0.3])), np.array([0.0, 0.0, 1.0]))
    return source, transform_points(truth, source[:200]), truth


def test_global_then_local_chains_the_stages(pair):
    source, target, truth = pair
    reg = GlobalThenLocal(FixedPose("g", truth), FixedPose("l", needs_init=True))
    result = reg.register(source, target)
    np.testing.assert_allclose(result.target_T_source, truth)
    assert result.iterations == 2 and result.extras["start"] == "global"
    assert reg.name == "g+l"


def test_a_better_init_beats_a_wrong_global_pose(pair):
    source, target, truth = pair
    wrong = truth @ make_pose(rotvec_to_matrix(np.array([0.0, 0.0, np.pi])), None)
    reg = GlobalThenLocal(FixedPose("g", wrong), FixedPose("l", needs_init=True))
    result = reg.register(source, target, init=truth)
    np.testing.assert_allclose(result.target_T_source, truth)
    assert result.extras["start"] == "init"
    # without an init the (wrong) global pose is all there is
    assert not np.allclose(reg.register(source, target).target_T_source, truth)


class NormalsTaker(FixedPose):
    """A local registrar that takes source normals and records what it was given."""

    uses_source_normals = True

    def register(self, source, target, init=None, source_normals=None):
        self.normals = getattr(self, "normals", []) + [source_normals]
        return super().register(source, target, init)


def test_global_then_local_passes_source_normals_to_the_stages_that_take_them(pair):
    source, target, truth = pair
    normals = np.tile([0.0, 0.0, 1.0], (len(source), 1))
    plain = FixedPose("g", truth)
    local = NormalsTaker("l", needs_init=True)
    reg = GlobalThenLocal(plain, local)
    assert reg.uses_source_normals and not GlobalThenLocal(plain, FixedPose("l2", needs_init=True)).uses_source_normals
    reg.register(source, target, init=truth, source_normals=normals)  # global stage never sees them
    assert len(local.normals) == 2 and all(n is normals for n in local.normals)  # from the global pose and the init
    reg.register(source, target)
    assert local.normals[-1] is None


def test_check_clouds_rejects_bad_input(pair):
    source, target, _ = pair
    with pytest.raises(RegistrationError, match="at least 3"):
        check_clouds(source[:2], target)
    with pytest.raises(RegistrationError, match="finite"):
        check_clouds(np.full((5, 3), np.nan), target)
    with pytest.raises(RegistrationError, match=r"\(N, 3\)"):
        check_clouds(source[:, :2], target)
    with pytest.raises(RegistrationError, match="expects an initial"):
        check_clouds(source, target, needs_init=True)
    with pytest.raises(RegistrationError, match="rigid"):
        check_clouds(source, target, init=np.ones((4, 4)))

