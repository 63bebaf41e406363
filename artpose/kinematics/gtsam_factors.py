"""The joint solve's GTSAM factors: the variable keys (``camera_T_root`` as Pose3 at ROOT_KEY,
joint j's state as a scalar at ``joint_key(j)``), one part's stacked point residual through
forward kinematics with its analytic jacobians (point-to-plane or point-to-point, metres scaled by
sqrt weight / sigma), and the soft barriers at the joints' limits."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from artpose.kinematics.tree import KinematicTree

__all__ = ["ROOT_KEY", "joint_key", "limits_error", "part_error", "parts_error", "part_residual", "StackedParts",
           "stacked_residual"]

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


@dataclass
class StackedParts:
    """Every part's correspondences stacked for one factor: ``part`` (R,) the part of each row,
    model points ``x`` and normals ``normals`` (R, 3) in their part frames, observed ``y`` (R, 3)
    in the camera frame, ``scale`` (R,) (sqrt weight / sigma); ``joints`` the joints that move any
    of the parts (the factor's keys after the root), ``rows[c]`` the rows that ``joints[c]`` moves
    and ``segments`` each block's (part, slice of its rows)."""

    part: np.ndarray
    x: np.ndarray
    normals: np.ndarray
    y: np.ndarray
    scale: np.ndarray
    joints: list[int]
    rows: list[np.ndarray]
    segments: list[tuple[int, slice]]

    @staticmethod
    def of(tree: KinematicTree, blocks: list[tuple]) -> "StackedParts":
        """From blocks [(part, x_part, normals_part, y_camera, scale)], in order."""
        part = np.concatenate([np.full(len(b[1]), b[0]) for b in blocks])
        chains = [tree.chain_joints(b[0]) for b in blocks]
        joints = sorted({j for chain in chains for j in chain})
        ends = np.cumsum([len(b[1]) for b in blocks])
        segments = [(b[0], slice(int(e - len(b[1])), int(e))) for b, e in zip(blocks, ends)]
        moved = {j: [np.arange(s.start, s.stop) for (_, s), chain in zip(segments, chains) if j in chain]
                 for j in joints}
        rows = [np.concatenate(moved[j]) for j in joints]
        return StackedParts(part, *(np.concatenate([b[k] for b in blocks]) for k in range(1, 5)), joints, rows,
                            segments)


def stacked_residual(tree: KinematicTree, stacked: StackedParts, camera_T_root: np.ndarray, q: np.ndarray,
                     jacobians: list | None = None) -> np.ndarray:
    """Point-to-plane rows of every part at once (:func:`part_residual`'s rows, stacked in the
    blocks' order); fills ``jacobians`` [d/d root (R, 6), d/d each of ``stacked.joints`` (R, 1)]
    when given, a joint's rows zero where it moves no part."""
    camera_T_part, camera_T_joint = tree.poses(camera_T_root, q)
    y, n = np.empty_like(stacked.x), np.empty_like(stacked.normals)
    for p, rows in stacked.segments:  # each part's rows are one slice
        rotation = camera_T_part[p][:3, :3]
        y[rows] = stacked.x[rows] @ rotation.T + camera_T_part[p][:3, 3]
        n[rows] = stacked.normals[rows] @ rotation.T
    d = y - stacked.y
    r = stacked.scale * np.einsum("ni,ni->n", n, d)
    if jacobians is None:
        return r
    rot_root = camera_T_root[:3, :3]
    jr = np.empty((len(y), 6))
    jr[:, :3] = _cross(n, d - (y - camera_T_root[:3, 3])) @ rot_root
    jr[:, 3:] = n @ rot_root
    jacobians[0] = stacked.scale[:, None] * jr
    for c, (j, rows) in enumerate(zip(stacked.joints, stacked.rows)):
        p = tree.joint_part[j]
        pj = tree.part_joint[p]
        axis = camera_T_joint[p][:3, :3] @ pj.axis
        n_j, d_j = n[rows], d[rows]
        if pj.angular:  # dy = a x (y - o) dq, dn = a x n dq
            jq = np.einsum("ni,ni->n", n_j, _cross(axis, y[rows] - camera_T_joint[p][:3, 3])) \
                + np.einsum("ni,ni->n", d_j, _cross(axis, n_j))
        else:  # dy = a dq
            jq = n_j @ axis
        column = np.zeros((len(y), 1))
        column[rows, 0] = stacked.scale[rows] * jq
        jacobians[1 + c] = column
    return r


def parts_error(tree, stacked, this, values, jacobians):
    """GTSAM error function of every part's point-to-plane rows in one factor (keys: ROOT_KEY,
    then ``joint_key(j)`` for each of ``stacked.joints``): one crossing between GTSAM and Python
    per evaluation instead of one per part."""
    camera_T_root = values.atPose3(ROOT_KEY).matrix()
    q = np.array([values.atDouble(joint_key(j)) for j in range(tree.num_joints)])
    return stacked_residual(tree, stacked, camera_T_root, q, jacobians)


def limits_error(lower, upper, sigma, this, values, jacobians):
    """Soft barriers at the limits of the factor's joints, one row each: zero inside [lower, upper],
    linear outside, divided by sigma (lower, upper, sigma: arrays, one entry per key)."""
    keys = this.keys()
    q = np.array([values.atDouble(key) for key in keys])
    outside = q - np.minimum(np.maximum(q, lower), upper)
    if jacobians is not None:
        for b in range(len(keys)):
            column = np.zeros((len(keys), 1))
            column[b, 0] = 1.0 / sigma[b] if outside[b] != 0.0 else 0.0
            jacobians[b] = column
    return outside / sigma
