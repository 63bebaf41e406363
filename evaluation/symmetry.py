"""Discrete self-symmetries of a rigid part, for symmetry-aware errors (ADD-S style).

A symmetry of a part is a rotation about its surface centroid that maps its surface onto itself: a
box turned half a turn about a face normal, a cylinder turned about its axis. A pose estimate of a
symmetric part that differs from the truth by such a rotation explains every observation as well
as the truth does; the symmetry-aware rotation error is the smallest over the part's symmetries.

Candidates are the 24 rotations of the octahedral group in the part's principal-axes frame
(eigenvectors of the area-weighted second moment of its surface) and the rotations about each principal
axis in steps of ``REVOLUTION_STEP_DEG`` (bodies of revolution). A candidate fits when
``FIT_QUANTILE`` of the surface samples it moves lie within ``SYMMETRY_TOLERANCE`` of the part's
diagonal from the part's surface (exact point-to-triangle distances; a quantile, not the mean, so
that a small handle breaks the symmetry of a round door). A fitting candidate turned less than
``MIN_SYMMETRY_DEG`` from one already kept (best fits first) is kept only when every turn about
its axis fits (a body of revolution): a slight turn of a flat plate moves few of its points off
its own plane and would fit otherwise. The identity is always kept, first.
"""
from __future__ import annotations

import itertools

import numpy as np

from artpose.geometry import axis_angle_matrix, rotation_error_deg
from artpose.model import Mesh

__all__ = ["SYMMETRY_TOLERANCE", "FIT_QUANTILE", "REVOLUTION_STEP_DEG", "MIN_SYMMETRY_DEG", "octahedral_rotations", "principal_axes",
           "candidate_rotations", "part_symmetries", "symmetric_rotation_error_deg", "add_s"]

#: a candidate fits when FIT_QUANTILE of the moved samples lie within this fraction of the part's
#: diagonal of its surface
SYMMETRY_TOLERANCE = 0.002
FIT_QUANTILE = 0.95
#: degrees between the candidate rotations about each principal axis
REVOLUTION_STEP_DEG = 2.0
#: fitting candidates turned less (degrees) are kept only for bodies of revolution
MIN_SYMMETRY_DEG = 15.0
#: two kept rotations closer than this (degrees) are one
_SAME_DEG = 0.1


def octahedral_rotations() -> np.ndarray:
    """The 24 rotations (24, 3, 3) that map the coordinate axes onto themselves (signed
    permutation matrices of determinant +1), the identity first."""
    out = []
    for order in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            matrix = np.zeros((3, 3))
            matrix[range(3), order] = signs
            if np.linalg.det(matrix) > 0:
                out.append(matrix)
    return np.stack(out)


def principal_axes(mesh: Mesh, centre: np.ndarray) -> np.ndarray:
    """The principal axes (3, 3), one per column, of the surface of ``mesh`` about ``centre``:
    the eigenvectors of its area-weighted second moment (exact per triangle), largest first, a
    right-handed frame."""
    corners = mesh.vertices[mesh.faces] - np.asarray(centre, dtype=float)  # (F, 3, 3)
    total = corners.sum(axis=1)
    # a triangle's second moment over its area: (sum of v v^T over its corners + s s^T) / 12, s = their sum
    moments = np.einsum("fci,fcj->fij", corners, corners) + np.einsum("fi,fj->fij", total, total)
    _, vectors = np.linalg.eigh(np.einsum("f,fij->ij", mesh.triangle_areas, moments) / 12.0)
    axes = vectors[:, ::-1].copy()
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1.0
    return axes


def candidate_rotations(axes: np.ndarray, step_deg: float = REVOLUTION_STEP_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Candidate symmetries (K, 3, 3) in the part frame for principal ``axes`` (3, 3): the
    octahedral group expressed in the axes' frame, then the turns about each axis by multiples of
    ``step_deg`` degrees; and per candidate the axis (column of ``axes``) it turns about, -1 for
    the group's."""
    group = axes @ octahedral_rotations() @ axes.T
    angles = np.radians(np.arange(step_deg, 360.0 - 1e-9, step_deg))
    turns = [axis_angle_matrix(axes[:, k], angles) for k in range(3)]
    about = np.concatenate([np.full(len(group), -1), np.repeat(np.arange(3), len(angles))])
    return np.concatenate([group, *turns]), about


def _surface_distance(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """Distance (same unit as the mesh) of every point (N, 3) to the nearest triangle of ``mesh``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))).numpy()


def part_symmetries(mesh: Mesh, centre: np.ndarray, samples: np.ndarray, tolerance: float = SYMMETRY_TOLERANCE,
                    step_deg: float = REVOLUTION_STEP_DEG) -> np.ndarray:
    """The symmetries of a part (K, 4, 4), part-frame transforms ``part_T_part`` turning about
    ``centre`` (its surface centroid), identity first: the candidate rotations
    (:func:`candidate_rotations` of its principal axes) under which ``samples``, its surface
    samples in the part frame, moved lie within ``tolerance`` of the part's diagonal of
    its surface (``FIT_QUANTILE`` of them); of those within ``MIN_SYMMETRY_DEG`` of a better one only the turns
    of a body of revolution."""
    centre = np.asarray(centre, dtype=float)
    candidates, about = candidate_rotations(principal_axes(mesh, centre), step_deg)
    offsets = np.asarray(samples, dtype=float) - centre
    moved = np.einsum("kij,nj->kni", candidates, offsets) + centre
    diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    distances = _surface_distance(mesh, moved.reshape(-1, 3)).reshape(len(candidates), -1)
    distance = np.quantile(distances, FIT_QUANTILE, axis=1)
    fits = distance < tolerance * diagonal
    revolution = np.array([bool(fits[about == k].all()) for k in range(3)] + [False])  # [-1]: the group's
    kept: list[np.ndarray] = [np.eye(3)]
    for index in np.flatnonzero(fits)[np.argsort(distance[fits], kind="stable")]:  # the best fits first
        nearest = float(np.min(rotation_error_deg(np.stack(kept), candidates[index])))
        if nearest > (_SAME_DEG if revolution[about[index]] else MIN_SYMMETRY_DEG):
            kept.append(candidates[index])
    transforms = np.tile(np.eye(4), (len(kept), 1, 1))
    transforms[:, :3, :3] = kept
    transforms[:, :3, 3] = centre - np.stack(kept) @ centre
    return transforms


def symmetric_rotation_error_deg(camera_T_est: np.ndarray, camera_T_true: np.ndarray,
                                 symmetries: np.ndarray) -> float:
    """The smallest rotation error (degrees) of the estimate against the truth turned by any of
    the part's ``symmetries`` (K, 4, 4); the plain error when the identity is the only one."""
    return float(np.min(rotation_error_deg(camera_T_est[:3, :3], camera_T_true[:3, :3] @ symmetries[:, :3, :3])))


def add_s(estimated_points: np.ndarray, true_points: np.ndarray) -> float:
    """ADD-S: the mean distance from each model point posed by the estimate to the nearest model
    point posed by the truth (same unit as the points)."""
    from scipy.spatial import cKDTree

    return float(cKDTree(true_points).query(estimated_points)[0].mean())
