"""Batched point-to-plane ICP of one rigid model against one observed cloud from many start poses
at once: Cauchy-weighted Gauss-Newton steps with batched nearest neighbours and 6x6 solves
(metres, camera frame)."""
from __future__ import annotations

import numpy as np

from artpose.geometry import NearestNeighbours, make_pose, rotvec_to_matrix

__all__ = ["NearestGrid", "point_to_plane_steps"]


def point_to_plane_steps(poses: np.ndarray, points: np.ndarray, tree: NearestNeighbours, model_normals: np.ndarray,
                         sigma: float, iterations: int) -> np.ndarray:
    """``iterations`` Cauchy-weighted (scale ``sigma``, metres) point-to-plane Gauss-Newton steps of
    camera_T_model poses (B, 4, 4) that bring the observed ``points`` (M, 3, camera frame) onto the
    model points of ``tree`` (a NearestNeighbours or a :class:`NearestGrid`, model frame; unit normals ``model_normals``, one per tree point), each
    observed point matched to its nearest model point at every step; returns the moved poses."""
    for _ in range(iterations):
        rotations = poses[:, :3, :3]
        local = (points[None] - poses[:, None, :3, 3]) @ rotations  # camera -> model frame
        dist, index = tree.query(local)
        weights = 1.0 / (1.0 + (dist / sigma) ** 2)
        source = tree.points[index] @ np.swapaxes(rotations, 1, 2) + poses[:, None, :3, 3]
        normal = model_normals[index] @ np.swapaxes(rotations, 1, 2)
        residual = (normal * (source - points[None])).sum(-1)
        jacobian = np.concatenate([np.cross(source, normal), normal], axis=-1)  # (B, M, 6)
        weighted = jacobian * weights[..., None]
        hessian = np.swapaxes(weighted, 1, 2) @ jacobian
        hessian += 1e-6 * np.trace(hessian, axis1=1, axis2=2)[:, None, None] * np.eye(6)
        gradient = (weighted * residual[..., None]).sum(axis=1)
        step = -np.linalg.solve(hessian, gradient[..., None])[..., 0]
        delta = make_pose(rotvec_to_matrix(step[:, :3]), step[:, 3:])
        poses = delta @ poses
    return poses


class NearestGrid:
    """Approximate nearest model points by lookup: a voxel grid (``cells`` voxels along the
    model's longest side plus ``margin``, metres, on every side) holding the index of the model
    point nearest each voxel centre; a query point takes its voxel's (points outside the grid
    their nearest boundary voxel's). Same interface as NearestNeighbours' ``query`` and
    ``points``; a coarse ICP step needs only a nearby point on the right face."""

    def __init__(self, points: np.ndarray, margin: float, cells: int = 32):
        self.points = np.asarray(points, dtype=float)
        lower, upper = self.points.min(0) - margin, self.points.max(0) + margin
        self.voxel = float((upper - lower).max()) / cells
        self.origin = lower
        self.shape = np.maximum(np.ceil((upper - lower) / self.voxel).astype(np.int64), 1)
        axes = [self.origin[k] + (np.arange(self.shape[k]) + 0.5) * self.voxel for k in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        self.index = NearestNeighbours(self.points).query(centres)[1]

    def query(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (metres) to, and indices of, the looked-up model point of each query (..., 3)."""
        queries = np.asarray(queries, dtype=float)
        cell = np.clip(((queries - self.origin) / self.voxel).astype(np.int64), 0, self.shape - 1)
        idx = self.index[(cell[..., 0] * self.shape[1] + cell[..., 1]) * self.shape[2] + cell[..., 2]]
        return np.linalg.norm(queries - self.points[idx], axis=-1), idx

    def __repr__(self) -> str:
        return f"NearestGrid(points={len(self.points)}, voxel={self.voxel:.4g} m, shape={tuple(self.shape)})"
