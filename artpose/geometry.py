"""SE(3) helpers, rotations, chamfer distances and nearest neighbours.

Poses are 4x4 float64 homogeneous matrices named ``a_T_b`` (the pose of frame b in frame a);
``a_T_c = a_T_b @ b_T_c``. Points are (N, 3) float arrays; every function is vectorised over points.
"""
from __future__ import annotations

from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from artpose.errors import RegistrationError

__all__ = [
    "make_pose", "invert_pose", "transform_points", "rpy_to_matrix", "axis_angle_matrix",
    "rotvec_to_matrix", "matrix_to_rotvec", "rotation_angle", "rotation_error_deg",
    "is_rigid", "check_rigid", "project_to_rigid", "random_rotation", "perturb_pose",
    "chamfer_distance", "directed_distances", "batched_chamfer", "NearestNeighbours",
    "bounding_box", "bounding_box_diagonal", "wrap_angle",
]


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angles (radians) wrapped to [-pi, pi)."""
    return (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def make_pose(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """4x4 pose from a (..., 3, 3) rotation and a (..., 3) translation (either may be None)."""
    batch = ()
    if rotation is not None:
        batch = np.shape(rotation)[:-2]
    elif translation is not None:
        batch = np.shape(translation)[:-1]
    pose = np.broadcast_to(np.eye(4), (*batch, 4, 4)).copy()
    if rotation is not None:
        pose[..., :3, :3] = rotation
    if translation is not None:
        pose[..., :3, 3] = translation
    return pose


def invert_pose(a_T_b: np.ndarray) -> np.ndarray:
    """b_T_a from a_T_b, exact for rigid transforms; works on (..., 4, 4)."""
    rotation = np.swapaxes(a_T_b[..., :3, :3], -1, -2)
    translation = -np.einsum("...ij,...j->...i", rotation, a_T_b[..., :3, 3])
    return make_pose(rotation, translation)


def transform_points(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Points given in frame b expressed in frame a. (4,4)x(N,3) -> (N,3); (K,4,4)x(N,3) -> (K,N,3)."""
    rotation = a_T_b[..., :3, :3]
    translation = a_T_b[..., :3, 3]
    return np.einsum("...ij,nj->...ni", rotation, points_b) + translation[..., None, :]


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a rotation matrix: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return Rotation.from_euler("xyz", np.asarray(rpy, dtype=float)).as_matrix()


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotations about a unit ``axis`` (3,) by ``angle`` (...,) -> (..., 3, 3), Rodrigues' formula."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) (axis * angle, radians) to matrices (..., 3, 3)."""
    rotvec = np.asarray(rotvec, dtype=float)
    return Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_matrix().reshape(*rotvec.shape[:-1], 3, 3)


def matrix_to_rotvec(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to rotation vectors (..., 3)."""
    rotation = np.asarray(rotation, dtype=float)
    return Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_rotvec().reshape(*rotation.shape[:-2], 3)


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) of rotation matrices (..., 3, 3), numerically safe near 0 and pi."""
    trace = np.trace(rotation, axis1=-2, axis2=-1)
    cos = np.clip((trace - 1.0) / 2.0, -1.0, 1.0)
    # arctan2 form keeps precision for tiny angles where arccos loses it
    skew = rotation - np.swapaxes(rotation, -1, -2)
    sin = 0.5 * np.linalg.norm(np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1), axis=-1)
    return np.arctan2(sin, cos)


def rotation_error_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> np.ndarray:
    """Geodesic distance in degrees between rotations (..., 3, 3) (or the rotation blocks of poses)."""
    ra = rotation_a[..., :3, :3]
    rb = rotation_b[..., :3, :3]
    return np.degrees(rotation_angle(np.swapaxes(ra, -1, -2) @ rb))


def is_rigid(pose: np.ndarray, tol: float = 1e-6) -> bool:
    """True when ``pose`` is a finite 4x4 matrix with an orthonormal, right-handed rotation block."""
    pose = np.asarray(pose)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    rotation = pose[:3, :3]
    return bool(
        np.allclose(rotation.T @ rotation, np.eye(3), atol=tol)
        and abs(np.linalg.det(rotation) - 1.0) < tol * 10
        and np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=tol)
    )


def check_rigid(pose: np.ndarray, name: str = "pose", tol: float = 1e-4) -> np.ndarray:
    """Return ``pose`` as float64 (4,4), or raise RegistrationError saying what was expected."""
    arr = np.asarray(pose, dtype=float)
    if arr.shape != (4, 4):
        raise RegistrationError(f"{name}: expected a 4x4 matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RegistrationError(f"{name}: expected finite values, got NaN or inf")
    if not is_rigid(arr, tol):
        raise RegistrationError(
            f"{name}: expected a rigid transform (orthonormal rotation with det +1, last row 0 0 0 1)"
        )
    return arr


def project_to_rigid(pose: np.ndarray) -> np.ndarray:
    """Nearest rigid transform (SVD projection of the rotation block); removes accumulated drift."""
    u, _, vt = np.linalg.svd(pose[..., :3, :3])
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return make_pose(u @ vt, pose[..., :3, 3])


def random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """Rotation about a uniformly random axis by an angle uniform in [0, max_angle] radians."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return axis_angle_matrix(axis, rng.uniform(0.0, max_angle))


def perturb_pose(
    a_T_b: np.ndarray, rng: np.random.Generator, max_angle: float, max_translation: float
) -> np.ndarray:
    """a_T_b moved by a random rotation (about frame b's origin, <= max_angle radians) and a random
    translation (uniform direction, length <= max_translation, in frame a)."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    delta_rotation = random_rotation(rng, max_angle)
    out = a_T_b.copy()
    out[:3, :3] = delta_rotation @ a_T_b[:3, :3]
    out[:3, 3] = a_T_b[:3, 3] + direction * rng.uniform(0.0, max_translation)
    return out


def bounding_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (lower (3,), upper (3,)) of the axis-aligned box of (N, 3) points. Reduced column by
    column: the same values as ``points.min(axis=0)`` / ``max(axis=0)``, whose strided reduction
    over rows of 3 is slower."""
    points = np.asarray(points)
    columns = [points[:, k] for k in range(points.shape[1])]
    return np.array([c.min() for c in columns]), np.array([c.max() for c in columns])


def bounding_box_diagonal(points: np.ndarray) -> float:
    """Length (metres) of the axis-aligned bounding-box diagonal of (N, 3) points."""
    lower, upper = bounding_box(points)
    return float(np.linalg.norm(upper - lower))


class NearestNeighbours:
    """A KD-tree over fixed points; queries accept any leading batch shape (..., 3).

    The tree is split at sliding midpoints (``balanced_tree=False``) instead of medians: the same
    nearest neighbours, built faster and queried as fast on surface samples."""

    def __init__(self, points: np.ndarray):
        self.points = np.asarray(points, dtype=float)
        self.tree = cKDTree(self.points, balanced_tree=False)

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Corners (lower, upper) of the stored points' axis-aligned box."""
        return bounding_box(self.points)

    def box_distances(self, queries: np.ndarray) -> np.ndarray:
        """Distance (metres) from each query point (M, 3) to the stored points' box: a lower bound of
        its nearest-neighbour distance, for skipping the points that cannot be near enough."""
        lower, upper = self.bounds
        return np.linalg.norm(queries - np.clip(queries, lower, upper), axis=-1)

    def query(self, queries: np.ndarray, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Distances (metres) and indices of the nearest stored point for each query point."""
        queries = np.asarray(queries, dtype=float)
        dist, idx = self.tree.query(queries.reshape(-1, 3), workers=workers)
        return dist.reshape(queries.shape[:-1]), idx.reshape(queries.shape[:-1])


def directed_distances(from_points: np.ndarray, to_points: np.ndarray) -> np.ndarray:
    """For every point of ``from_points`` the distance (metres) to its nearest point in ``to_points``."""
    return NearestNeighbours(to_points).query(from_points)[0]


def chamfer_distance(source: np.ndarray, target: np.ndarray, mode: str = "two-sided") -> float:
    """Mean nearest-neighbour distance in metres (lower is better).

    mode ``two-sided``: mean(source->target) + mean(target->source) (the paper's Eq. 3 form);
    ``target-to-source``: mean over target points only, the partial-observation form that is
    minimal at the true pose even when the target sees only part of the source.
    """
    t2s = directed_distances(target, source).mean()
    if mode == "target-to-source":
        return float(t2s)
    if mode != "two-sided":
        raise ValueError(f"mode: expected 'two-sided' or 'target-to-source', got {mode!r}")
    return float(t2s + directed_distances(source, target).mean())


def batched_chamfer(
    source_tree: NearestNeighbours,
    target_tree: NearestNeighbours,
    target_T_source: np.ndarray,
    mode: str = "target-to-source",
) -> np.ndarray:
    """Chamfer distances (K,) of K candidate poses (K, 4, 4) with two fixed KD-trees and one stacked
    query per direction: target->source distances are found by moving the target into the source
    frame (source_T_target @ y), so no tree is rebuilt per candidate.
    """
    source_T_target = invert_pose(target_T_source)
    target_in_source = transform_points(source_T_target, target_tree.points)  # (K, M, 3)
    t2s = source_tree.query(target_in_source)[0].mean(axis=-1)
    if mode == "target-to-source":
        return t2s
    source_in_target = transform_points(target_T_source, source_tree.points)  # (K, N, 3)
    return t2s + target_tree.query(source_in_target)[0].mean(axis=-1)
