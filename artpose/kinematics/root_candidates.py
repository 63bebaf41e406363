"""The joint solve's root candidates: a box-shaped root looks the same turned half round, so the
given root pose and the observation's init are tried with their 180-degree flips about the root's
principal axes, the flips that fit the observed root points about as well kept."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from artpose.geometry import axis_angle_matrix, invert_pose, make_pose
from artpose.kinematics.samples import subsample
from artpose.model import ArticulatedObject
from artpose.observation import Observation

if TYPE_CHECKING:
    from artpose.kinematics.gtsam_solver import GtsamJointSolver

__all__ = ["root_candidates"]


def root_candidates(model: ArticulatedObject, samples, observed: list[np.ndarray], camera_T_root_init: np.ndarray,
                    observation: Observation, truncate: float, config: GtsamJointSolver) -> list[np.ndarray]:
    """Start poses of the root (camera_T_root): the given one, the observation's init when it
    differs, and (``config.flip_candidates``) each turned half round about the root's principal
    axes; a flip is kept when the observed root points fit it within ``config.flip_fit`` times the
    best given pose's mean truncated distance plus ``config.flip_slack`` of the diagonal."""
    bases = [np.asarray(camera_T_root_init, dtype=float)]
    if observation.init_root_pose is not None:
        other = observation.init_root_pose
        if not np.allclose(other, bases[0], atol=1e-9):
            bases.append(other)
    if not config.flip_candidates or not samples.has_geometry(0):
        return bases
    points = samples.points[0]
    centre = points.mean(axis=0)
    _, _, axes = np.linalg.svd(points - centre, full_matrices=False)
    flips = []
    for axis in axes:
        flip = make_pose(axis_angle_matrix(axis, np.pi), centre - axis_angle_matrix(axis, np.pi) @ centre)
        flips.append(flip)
    candidates = []
    for base in bases:
        candidates.append(base)
        candidates.extend(base @ f for f in flips)
    # keep the given poses, and the flips that fit the observed root about as well as they do
    root_obs = subsample(observed[0], config.scan_points)
    if len(root_obs) < config.few_points:
        return candidates
    fits = []
    for c in candidates:
        in_root = root_obs @ invert_pose(c)[:3, :3].T + invert_pose(c)[:3, 3]
        fits.append(float(np.minimum(samples.trees[0].query(in_root)[0], truncate).mean()))
    stride = len(flips) + 1
    best_base = min(fits[i * stride] for i in range(len(bases)))
    return [c for k, (c, f) in enumerate(zip(candidates, fits))
            if k % stride == 0 or f <= config.flip_fit * best_base + config.flip_slack * model.diagonal]
