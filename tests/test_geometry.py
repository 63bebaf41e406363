from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from artpose.errors import RegistrationError
from artpose.geometry import (
    NearestNeighbours, axis_angle_matrix, batched_chamfer, chamfer_distance, check_rigid, invert_pose,
    is_rigid, make_pose, matrix_to_rotvec, perturb_pose, project_to_rigid, rotation_error_deg,
    rotvec_to_matrix, rpy_to_matrix, transform_points,
)

finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
rotvecs = arrays(np.float64, 3, elements=finite)
translations = arrays(np.float64, 3, elements=st.floats(-5, 5, allow_nan=False))


def pose_of(rv, t):
    return make_pose(rotvec_to_matrix(rv), t)


@settings(max_examples=50, deadline=None)
@given(rotvecs, translations)
def test_inverse_composes_to_identity(rv, t):
    a_T_b = pose_of(rv, t)
    np.testing.assert_allclose(a_T_b @ invert_pose(a_T_b), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert_pose(a_T_b) @ a_T_b, np.eye(4), atol=1e-9)
    assert is_rigid(invert_pose(a_T_b))


@settings(max_examples=50, deadline=None)
@given(rotvecs, translations, rotvecs, translations)
def test_composition_matches_sequential_transforms(rv1, t1, rv2, t2):
    a_T_b, b_T_c = pose_of(rv1, t1), pose_of(rv2, t2)
    pts = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(transform_points(a_T_b @ b_T_c, pts),
                               transform_points(a_T_b, transform_points(b_T_c, pts)), atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(arrays(np.float64, 3, elements=st.floats(-3.0, 3.0)))
def test_rotvec_round_trip(rv):
    if np.linalg.norm(rv) > np.pi - 1e-3:
        rv = rv / np.linalg.norm(rv) * (np.pi - 1e-3)
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(rv)), rv, atol=1e-7)


def test_rpy_is_rz_ry_rx():
    r, p, y = 0.3, -0.7, 1.1
    rx = axis_angle_matrix(np.array([1.0, 0, 0]), r)
    ry = axis_angle_matrix(np.array([0, 1.0, 0]), p)
    rz = axis_angle_matrix(np.array([0, 0, 1.0]), y)
    np.testing.assert_allclose(rpy_to_matrix([r, p, y]), rz @ ry @ rx, atol=1e-12)


def test_rotation_error_degrees_exact():
    a = axis_angle_matrix(np.array([0, 0, 1.0]), 0.0)
    for deg in (1e-4, 0.5, 30.0, 179.9):
        b = axis_angle_matrix(np.array([0, 1.0, 0]), np.radians(deg))
        assert rotation_error_deg(a, b) == pytest.approx(deg, rel=1e-6, abs=1e-7)


def test_transform_points_batched():
    poses = np.stack([pose_of(np.array([0.1 * k, 0, 0]), np.array([k, 0, 0])) for k in range(4)])
    pts = np.random.default_rng(1).normal(size=(7, 3))
    out = transform_points(poses, pts)
    assert out.shape == (4, 7, 3)
    for k in range(4):
        np.testing.assert_allclose(out[k], transform_points(poses[k], pts))


def test_check_rigid_rejects_bad_matrices():
    with pytest.raises(RegistrationError, match="4x4"):
        check_rigid(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(RegistrationError, match="rigid"):
        check_rigid(bad)
    nan = np.eye(4)
    nan[1, 3] = np.nan
    with pytest.raises(RegistrationError, match="finite"):
        check_rigid(nan)
    reflect = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(RegistrationError):
        check_rigid(reflect)


def test_project_to_rigid_repairs_drift():
    pose = pose_of(np.array([0.2, 0.1, -0.3]), np.array([1, 2, 3]))
    noisy = pose.copy()
    noisy[:3, :3] += 1e-3 * np.random.default_rng(2).normal(size=(3, 3))
    fixed = project_to_rigid(noisy)
    assert is_rigid(fixed)
    assert rotation_error_deg(fixed, pose) < 0.2


def test_perturb_pose_bounds_and_seed():
    rng = np.random.default_rng(3)
    base = pose_of(np.array([0.3, 0, 0]), np.array([0, 0, 1.0]))
    for _ in range(20):
        moved = perturb_pose(base, rng, np.radians(30), 0.05)
        assert rotation_error_deg(moved, base) <= 30 + 1e-9
        assert np.linalg.norm(moved[:3, 3] - base[:3, 3]) <= 0.05 + 1e-12
    a = perturb_pose(base, np.random.default_rng(9), 1.0, 1.0)
    b = perturb_pose(base, np.random.default_rng(9), 1.0, 1.0)
    np.testing.assert_array_equal(a, b)


def test_chamfer_zero_on_identical_and_partial():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(500, 3))
    assert chamfer_distance(src, src) == pytest.approx(0.0)
    partial = src[src[:, 0] > 0]
    assert chamfer_distance(src, partial, mode="target-to-source") == pytest.approx(0.0)
    assert chamfer_distance(src, partial, mode="two-sided") > 0.1
    with pytest.raises(ValueError):
        chamfer_distance(src, partial, mode="nope")


@pytest.mark.parametrize("mode", ["target-to-source", "two-sided"])
def test_batched_chamfer_matches_per_candidate(mode):
    rng = np.random.default_rng(5)
    src = rng.normal(size=(300, 3))
    tgt = src[:150] + 0.01 * rng.normal(size=(150, 3))
    poses = np.stack([pose_of(rng.normal(size=3) * 0.2, rng.normal(size=3) * 0.1) for _ in range(12)])
    got = batched_chamfer(NearestNeighbours(src), NearestNeighbours(tgt), poses, mode=mode)
    want = [chamfer_distance(transform_points(p, src), tgt, mode=mode) for p in poses]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_bounding_box_is_the_rows_min_and_max():
    from artpose.geometry import bounding_box, bounding_box_diagonal

    points = np.random.default_rng(4).normal(size=(1000, 3)) * [1.0, 5.0, 0.1]
    lower, upper = bounding_box(points)
    assert np.array_equal(lower, points.min(axis=0)) and np.array_equal(upper, points.max(axis=0))
    assert bounding_box_diagonal(points) == float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    assert bounding_box_diagonal(points[:1]) == 0.0
