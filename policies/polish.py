"""The inference-time polish: point-to-plane Gauss-Newton refinement of an episode's final pose on
the residual branch's points."""
from __future__ import annotations

import numpy as np

from artpose.geometry import rotvec_to_matrix
from policies.context import EpisodeContext
from policies.residual import cross_rows, gauss_newton_step, residual_targets, take_rows

__all__ = ["polish_pose"]


def polish_pose(ctx: EpisodeContext, pose: np.ndarray, iterations: int, sigma: float = 0.005,
                damping: float = 1e-6, tolerance: float = 1e-4) -> tuple[np.ndarray, int]:
    """Point-to-plane Gauss-Newton refinement of ``pose`` (target_T_source) on the residual
    branch's points: each iteration matches the residual target points, moved into the source
    frame, to their nearest dense source points p (normals n), and solves
    :func:`gauss_newton_step` for a motion of the source about its centroid c, with Cauchy weights
    1 / (1 + (d / sigma)^2) of the match distances d. Lengths are in units of the source diagonal
    (as the network's inputs). Stops after ``iterations`` or once a step is below ``tolerance``
    (radians and diagonals). Returns the pose and the iterations run."""
    pose = np.array(pose, dtype=float)
    diag = ctx.problem.diagonal
    target_cam = residual_targets(ctx)[1]
    points, pivot = ctx.dense_tree.data, ctx.pivot_source
    for done in range(int(iterations)):
        rotation, translation = pose[:3, :3], pose[:3, 3]
        target_src = (target_cam - translation) @ rotation
        dist, nearest = ctx.dense_tree.query(target_src)
        normals = take_rows(ctx.dense_normals, nearest)
        matched = np.take(points, nearest, axis=0)
        r = np.einsum("ij,ij->i", matched - target_src, normals) / diag
        jac = np.concatenate([cross_rows((matched - pivot) / diag, normals), normals], axis=1)
        step = gauss_newton_step(jac, r, 1.0 / (1.0 + (dist / (diag * sigma)) ** 2), damping)
        # p -> Rot(w) (p - c) + c + diag * tau in the source frame, then the pose
        turn = rotvec_to_matrix(step[:3])
        pose[:3, 3] = rotation @ (pivot - turn @ pivot + diag * step[3:]) + translation
        pose[:3, :3] = rotation @ turn
        if np.abs(step).max() < tolerance:
            return pose, done + 1
    return pose, int(iterations)
