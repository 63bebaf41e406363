"""The residual branch's inputs: point-to-plane residuals of the target against the moved dense
source, their lever arms and torques, and the damped Gauss-Newton step they give."""
from __future__ import annotations

import numpy as np
import torch

from policies.context import EpisodeContext

__all__ = ["residual_inputs", "gauss_newton_step", "residual_targets", "take_rows", "cross_rows"]


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays: the same arithmetic as np.cross without its axis handling."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def residual_targets(ctx: EpisodeContext) -> tuple[np.ndarray, np.ndarray]:
    """The residual branch's target points: normalised (the float32 values, held as float64 so that
    the arithmetic with float64 arrays skips a conversion per step) and in the camera frame (metres,
    float64); both computed once per episode and kept in ``ctx.residual_target_cam``."""
    if ctx.residual_target_cam is None:
        net_target = (ctx.net_target if ctx.residual_target is None else ctx.residual_target).astype(float)
        ctx.residual_target_cam = (net_target, net_target * ctx.problem.diagonal + ctx.centre)
    return ctx.residual_target_cam


def take_rows(normals: "LazyNormals | np.ndarray", idx: np.ndarray) -> np.ndarray:
    """``normals[idx]``; an array's rows by ``np.take`` (the same rows, in under half the time of fancy indexing)."""
    return np.take(normals, idx, axis=0) if isinstance(normals, np.ndarray) else normals[idx]


def _residual_geometry(ctx: EpisodeContext, pose: np.ndarray) -> tuple:
    """The pose-dependent part of :func:`residual_inputs`: the nearest dense source point of every
    residual target point and what follows from it alone. Cached in ``ctx`` for the last pose, so a
    stop step (pose unchanged, only the level moves on) skips the KD-tree query."""
    cached = ctx.residual_geometry
    if cached is not None and np.array_equal(cached[0], pose):
        return cached[1]
    rotation, translation = pose[:3, :3], pose[:3, 3]
    diag = ctx.problem.diagonal
    net_target, target_cam = residual_targets(ctx)
    target_src = (target_cam - translation) @ rotation  # into the source frame
    dist, nearest = ctx.dense_tree.query(target_src)
    normals = take_rows(ctx.dense_normals, nearest) @ rotation.T  # camera frame
    matched = ((np.take(ctx.dense_tree.data, nearest, axis=0) @ rotation.T + translation) - ctx.centre) / diag
    r = np.einsum("ij,ij->i", matched - net_target, normals)
    plane = r[:, None] * normals
    centroid = ((rotation @ ctx.pivot_source + translation) - ctx.centre) / diag
    lever = net_target - centroid
    # torque (y - c) x r n and the Jacobian's rotation columns (x - c) x n, as one row-wise product
    both = cross_rows(np.concatenate([lever, matched - centroid]), np.concatenate([plane, normals]))
    m = len(r)
    jac = np.concatenate([both[m:], normals], axis=1)
    geometry = (dist / diag, r, plane, lever, both[:m], jac)
    ctx.residual_geometry = (pose.copy(), geometry)
    return geometry


def residual_inputs(ctx: EpisodeContext, pose: np.ndarray, level: int, level_scale, radius: float,
                    damping: float = 1e-3) -> np.ndarray:
    """Inputs (M + 1, 13) of the residual branch at ``pose``, normalised camera-frame units.

    Rows 0..M-1, per target point y with nearest dense source point x (normal n): lever arm y - c
    (c the moved source centroid), the point-to-plane residual vector r n (r = n.(x - y)) in coarse
    units (/ radius) and zoomed by the level's step s (tanh(r n / 2s)), the zoomed torque
    tanh((y - c) x r n / 0.6s) and tanh(r / 2s).
    Row M: the damped Gauss-Newton step of the point-to-plane residuals (rotation about c, radians;
    translation) zoomed, tanh(step / s) for translation and tanh(angle / s_rot) for rotation, then the
    same unzoomed (x 10), and a 1: what one linearised ICP step would do, in units of this level's moves.
    """
    dist, r, plane, lever, torque, jac = _residual_geometry(ctx, pose)
    zoom = 2.0 * float(level_scale[level])
    m = len(r)
    out = np.empty((m + 1, 13), dtype=np.float32)  # float64 arithmetic, cast once per element
    out[:m, 0:3] = lever
    out[:m, 3:6] = plane / radius
    # torch's vectorised float64 tanh: within an ulp of numpy's, the same float32 values, faster
    zoomed = torch.from_numpy(np.concatenate([plane / zoom, torque / (0.3 * zoom), (r / zoom)[:, None]], axis=1))
    out[:m, 6:13] = zoomed.tanh_().numpy()
    step = gauss_newton_step(jac, r, 1.0 / (1.0 + (dist / (4 * zoom + 0.01)) ** 2), damping)
    rot_step = float(ctx.steps.rotation_rad[level])
    out[m] = np.concatenate([np.tanh(step[:3] / rot_step), np.tanh(step[3:] / (zoom / 2)), np.tanh(10 * step), [1.0]])
    return out


def gauss_newton_step(jac: np.ndarray, r: np.ndarray, weight: np.ndarray, damping: float) -> np.ndarray:
    """The damped, weighted Gauss-Newton step d (6,) of point-to-plane residuals ``r`` (M,) with
    Jacobian ``jac`` (M, 6) = [(x - c) x n, n]: (J^T W J / M + damping I) d = -J^T W r / M; d[:3] is a
    rotation about c (radians), d[3:] a translation (the residuals' units)."""
    weighted = (jac * weight[:, None]).T
    jtj = weighted @ jac / len(r) + damping * np.eye(6)
    return -np.linalg.solve(jtj, weighted @ r / len(r))
