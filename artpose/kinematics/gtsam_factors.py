"""The joint solve's GTSAM factors: the variable keys (``camera_T_root`` as Pose3 at ROOT_KEY,
joint j's state as a scalar at ``joint_key(j)``), one part's stacked point residual through
forward kinematics with its analytic jacobians (point-to-plane or point-to-point, metres scaled by
sqrt weight / sigma), and the soft barrier at a joint's limits."""
from __future__ import annotations

import numpy as np

from artpose.kinematics.tree import KinematicTree

__all__ = ["ROOT_KEY", "joint_key", "limit_error", "part_error", "part_residual"]

ROOT_KEY = 0


def joint_key(j: int) -> int:
    return 1 + j


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (N, 3) arrays (or one (3,) with (N, 3)); faster than np.cross."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def part_residual(tree: KinematicTree, part: int, camera_T_root: np.ndarray, q: np.ndarray,
                  x_part: np.ndarray, normals_part: np.ndarray, y_camera: np.ndarray, scale: np.ndarray,
                  plane: bool, jacobians: list | None = None) -> np.ndarray:
    """Stacked residual of one part's correspondences (model x_part <-> observed y_camera), each
    row multiplied by ``scale`` (N,) (sqrt weight / sigma). Point-to-plane: n(q)^T (T(q) x - y), one
    row per point, n the model normal moved with the part; point-to-point: T(q) x - y, three rows.
    Fills ``jacobians`` [d/d root (R, 6), d/d each chain joint (R, 1)...] when given (root perturbed
    on the right, tangent order rotation then translation, as gtsam.Pose3)."""
    if not plane:
        y, j_root, j_q = tree.point_jacobians(part, camera_T_root, q, x_part)
        r = (scale[:, None] * (y - y_camera)).reshape(-1)
        if jacobians is not None:
            jacobians[0] = (scale[:, None, None] * j_root).reshape(-1, 6)
            for c in range(j_q.shape[2]):
                jacobians[1 + c] = (scale[:, None] * j_q[:, :, c]).reshape(-1, 1)
        return r
    camera_T_part, camera_T_joint = tree.poses(camera_T_root, q)
    rotation = camera_T_part[part][:3, :3]
    y = x_part @ rotation.T + camera_T_part[part][:3, 3]
    n = normals_part @ rotation.T
    d = y - y_camera
    r = scale * np.einsum("ni,ni->n", n, d)
    if jacobians is None:
        return r
    # d r = dn . d + n . dy; root (right perturbation): dy = -[u]x R w + R v with u = y - t_root,
    # dn = -[n]x R w, so dr/dw = (n x (d - u)) R and dr/dv = n R
    rot_root = camera_T_root[:3, :3]
    u = y - camera_T_root[:3, 3]
    jr = np.empty((len(y), 6))
    jr[:, :3] = _cross(n, d - u) @ rot_root
    jr[:, 3:] = n @ rot_root
    jacobians[0] = scale[:, None] * jr
    for c, p in enumerate(tree.chain[part]):
        pj = tree.part_joint[p]
        axis = camera_T_joint[p][:3, :3] @ pj.axis
        if pj.angular:  # dy = a x (y - o) dq, dn = a x n dq
            jq = np.einsum("ni,ni->n", n, _cross(axis, y - camera_T_joint[p][:3, 3])) \
                + np.einsum("ni,ni->n", d, _cross(axis, n))
        else:  # dy = a dq
            jq = n @ axis
        jacobians[1 + c] = (scale * jq)[:, None]
    return r


def part_error(tree, part, x_part, normals_part, y_camera, scale, plane, this, values, jacobians):
    # every joint state, not only the chain's: the factors of one evaluation then share one
    # forward kinematics (KinematicTree.poses keeps its last result)
    camera_T_root = values.atPose3(ROOT_KEY).matrix()
    q = np.array([values.atDouble(joint_key(j)) for j in range(tree.num_joints)])
    return part_residual(tree, part, camera_T_root, q, x_part, normals_part, y_camera, scale, plane, jacobians)


def limit_error(lower, upper, sigma, this, values, jacobians):
    """Zero inside [lower, upper], linear outside: a soft barrier at the joint limits."""
    q = values.atDouble(this.keys()[0])
    outside = q - min(max(q, lower), upper)
    if jacobians is not None:
        jacobians[0] = np.array([[1.0 / sigma if outside != 0.0 else 0.0]])
    return np.array([outside / sigma])
