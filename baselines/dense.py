"""The dense (A-NCSH-style) row: per-point correspondences, per-part RANSAC, joint-constrained fit.

A-NCSH predicts a normalised coordinate for every observed point, fits every part rigidly with
RANSAC and then enforces the kinematic constraints. This row keeps that structure with hand-made
local features instead of a trained network:

1. every part of the model (q = 0, part frame) and every observed part are voxel-downsampled and
   described with FPFH; nearest features in both directions give dense correspondences;
2. a seeded RANSAC per part on those correspondences (vectorised triples, batched Kabsch) gives
   camera_T_part;
3. root candidates (the root's fit, every child's fit carried to the root, the given init) each get
   joint states part by part: the child's fit relative to its parent projected on the joint
   axis, competing with a grid over the joint range, the lowest chamfer winning;
4. the best candidate is refined on all points at once: root pose and joint states together,
   by the GTSAM joint solve of artpose.kinematics (``dense`` = ``dense+gtsam``) or by this
   module's robust least squares (``dense+lsq``: scipy, point-to-plane, correspondences and
   part membership re-associated between solves, joint limits as bounds).

In refine mode (``observation.init_root_pose`` given) correspondences farther than
``init_radius`` x diagonal from where the init puts them are dropped and the init itself is a
candidate; in global mode everything starts from the features.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from artpose.errors import ConfigError, ObservationError
from artpose.geometry import axis_angle_matrix, invert_pose, make_pose, rotation_error_deg, transform_points
from artpose.model import ArticulatedObject
from artpose.observation import Observation
from artpose.pipeline import Estimate
from baselines.dense_features import (PartCloud, _configure, describe, feature_matches, model_features,
                                      observed_parts, ransac_rigid)
from baselines.kinematic_fit import KinematicFit, PartFit, default_state

__all__ = ["DenseConfig", "DenseEstimator", "dense_estimator", "register_dense_keypoint"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DenseConfig:
    """Options of the dense row (distances in voxels or object diagonals, so they follow size).

    points_per_part: model surface samples per part; divisions: object diagonal / voxel;
    ransac_iterations / ransac_confidence: RANSAC hypotheses at most and stop confidence; inlier_voxels: RANSAC inlier
    distance in voxels; min_part_points: fewer observed points than this and the part gets no
    rigid fit (it still counts in the joint refinement); joint_grid: joint states tried per joint;
    refine_rounds: re-association rounds of the final least squares; init_radius: refine mode
    keeps correspondences within this fraction of the diagonal of the init, and root candidates
    within init_max_angle_deg of it; seed: RANSAC seed.
    """

    points_per_part: int = 2000
    divisions: float = 30.0
    ransac_iterations: int = 20000
    ransac_confidence: float = 0.999
    inlier_voxels: float = 1.5
    min_part_points: int = 15
    joint_grid: int = 24
    refine_rounds: int = 8
    init_radius: float = 0.35
    init_max_angle_deg: float = 60.0
    max_points: int = 1500
    seed: int = 0

    def __post_init__(self) -> None:
        if self.points_per_part < 50 or self.divisions <= 0 or self.ransac_iterations < 1:
            raise ConfigError("DenseConfig: expected points_per_part >= 50, divisions > 0, ransac_iterations >= 1")
        if not 0 < self.ransac_confidence < 1 or self.joint_grid < 2 or self.refine_rounds < 0:
            raise ConfigError("DenseConfig: expected 0 < ransac_confidence < 1, joint_grid >= 2, refine_rounds >= 0")


class DenseEstimator:
    """Dense correspondences -> per-part RANSAC -> joint-constrained refinement (see module doc).

    ``child_solver``: an optional :class:`artpose.kinematics` ChildSolver replacing the final
    least squares (``dense+gtsam``); it gets the chosen root pose and joint states as its start.
    """

    name = "dense"
    needs_init = False

    def __init__(self, config: DenseConfig | None = None, child_solver=None, **options):
        self.config = _configure(DenseConfig, config, options)
        self.child_solver = child_solver

    def estimate(self, model: ArticulatedObject, observation: Observation) -> Estimate:
        start = time.perf_counter()
        cfg = self.config
        features = model_features(model, cfg.points_per_part, cfg.seed, cfg.divisions)
        observed = observed_parts(model, observation)
        init = observation.init_root_pose
        fit = KinematicFit(model, observed, features.samples, model.diagonal, cfg.max_points, cfg.seed,
                           features.normals)
        if not fit.observed_parts:
            raise ObservationError("points: expected observed points on at least one part with geometry")
        # 1-2. dense correspondences and a rigid RANSAC fit per part
        part_fits = [self._fit_part(model, i, features.clouds[i], observed[i], features.voxels[i], init)
                     for i in range(len(model.parts))]
        # 3. root candidates, each completed with joint states; the lowest chamfer wins
        candidates = self._root_candidates(model, part_fits, init, features.samples, observed)
        best = None
        for camera_T_root in candidates:
            q = fit.solve_joints(camera_T_root, part_fits, cfg.joint_grid)
            cost = fit.cost(camera_T_root, q)
            if best is None or cost < best[0]:
                best = (cost, camera_T_root, q)
        _, camera_T_root, q = best
        # 4. joint-constrained refinement on all points
        voxel = min(features.voxels)
        solved = None
        if self.child_solver is not None:
            solution = self.child_solver.solve(model, observation, camera_T_root, q)
            solved = solution.camera_T_root, np.asarray(solution.q, dtype=float)
            if init is not None and rotation_error_deg(solved[0], init) > cfg.init_max_angle_deg:
                log.info("dense: the child solver left the init's neighbourhood; least squares instead")
                solved = None
        if solved is not None:
            camera_T_root, q = solved
        else:
            camera_T_root, q = fit.refine(camera_T_root, q, cfg.refine_rounds, 2.0 * voxel)
            # a second joint pass catches children the first root guess had misplaced
            q2 = fit.solve_joints(camera_T_root, None, cfg.joint_grid)
            if fit.cost(camera_T_root, q2) < fit.cost(camera_T_root, q) - 1e-9:
                camera_T_root, q = fit.refine(camera_T_root, q2, cfg.refine_rounds, 2.0 * voxel)
        base_T_link = model.forward_kinematics(q)
        unobserved = [p.frame_link for p in model.parts if not len(observed[p.index])]
        return Estimate(
            self.name,
            {link: camera_T_root @ base_T_link[link] for link in model.link_names},
            model.joint_dict(q),
            time.perf_counter() - start,
            unobserved,
            {"cost_m": fit.cost(camera_T_root, q), "candidates": len(candidates),
             "part_fitness": [f.fitness for f in part_fits]},
        )

    # -------------------------------------------------------------- stages
    def _fit_part(self, model: ArticulatedObject, index: int, model_cloud: PartCloud, points: np.ndarray,
                  voxel: float, init: np.ndarray | None) -> PartFit:
        cfg = self.config
        if len(model_cloud) < 3 or len(points) < cfg.min_part_points:
            return PartFit(None)
        observed_cloud = describe(points, voxel, viewpoint=np.zeros(3))
        if len(observed_cloud) < 3:
            return PartFit(None)
        matches = feature_matches(model_cloud.features, observed_cloud.features)
        if init is not None:
            matches = self._near_init(model, index, init, model_cloud.points[matches[:, 0]],
                                      observed_cloud.points[matches[:, 1]], matches)
        if len(matches) < 3:
            return PartFit(None, correspondences=len(matches))
        result = ransac_rigid(model_cloud.points[matches[:, 0]], observed_cloud.points[matches[:, 1]],
                              cfg.inlier_voxels * voxel, cfg.seed + index, cfg.ransac_iterations,
                              cfg.ransac_confidence)
        if result is None:
            return PartFit(None, correspondences=len(matches))
        return PartFit(result.target_T_source, result.inlier_fraction, len(matches))

    def _near_init(self, model: ArticulatedObject, index: int, camera_T_root: np.ndarray,
                   model_points: np.ndarray, observed_points: np.ndarray, matches: np.ndarray) -> np.ndarray:
        """Matches whose model point lands within init_radius x diagonal of its observed point
        for some joint state on a coarse grid (the joint states are unknown in refine mode)."""
        grid = np.stack([np.linspace(*j.range, 5) for j in model.movable_joints], axis=-1) if model.num_joints else np.zeros((1, 0))
        poses = camera_T_root @ np.stack([model.part_poses(qg)[index] for qg in grid])
        moved = transform_points(poses, model_points)  # (G, K, 3)
        gap = np.linalg.norm(moved - observed_points[None], axis=-1).min(axis=0)
        return matches[gap < self.config.init_radius * model.diagonal]

    def _root_candidates(self, model: ArticulatedObject, fits: list[PartFit], init: np.ndarray | None,
                         samples: list[np.ndarray], observed: list[np.ndarray]) -> list[np.ndarray]:
        """Root poses to try: the init (refine mode), the root's fit and, in global mode, every
        child's fit carried to the root at the zero state; each fitted pose also turned half a
        turn about the principal axes of its part (box-like parts fit their flips equally well;
        the kinematic chain tells them apart)."""
        candidates = [] if init is None else [init]
        q0 = np.array([default_state(j) for j in model.movable_joints])
        base_T_part = model.part_poses(q0)
        for part, fit in zip(model.parts, fits):
            if fit.camera_T_part is None or (init is not None and part.index > 0):
                continue  # once the root is seeded a child's fit says little about it
            part_T_base = invert_pose(base_T_part[part.index])
            for flip in _half_turns(samples[part.index]):
                candidates.append(fit.camera_T_part @ flip @ part_T_base)
        if init is not None:
            # refine mode: the init is within the protocol's error; far-off fits (flips) are not
            candidates = [c for c in candidates
                          if rotation_error_deg(c, init) <= self.config.init_max_angle_deg]
        if not candidates:
            log.warning("dense: no part could be fitted; starting from the observed centroid")
            centre = np.concatenate([o for o in observed if len(o)]).mean(axis=0)
            base_points = np.concatenate([transform_points(T, s) for T, s in zip(base_T_part, samples) if len(s)])
            candidates.append(make_pose(np.eye(3), centre - base_points.mean(axis=0)))
        return candidates


def _half_turns(points: np.ndarray) -> list[np.ndarray]:
    """part_T_part: identity and the half turns about the principal axes through the centroid."""
    if len(points) < 3:
        return [np.eye(4)]
    centre = points.mean(axis=0)
    _, _, axes = np.linalg.svd(points - centre, full_matrices=False)
    turns = [np.eye(4)]
    for axis in axes:
        rotation = axis_angle_matrix(axis / np.linalg.norm(axis), np.pi)
        turns.append(make_pose(rotation, centre - rotation @ centre))
    return turns


def dense_estimator(solver: str = "gtsam", **options) -> DenseEstimator:
    """The dense row with its joint-constrained refinement by ``solver``: ``gtsam`` (the GTSAM
    joint solve of artpose.kinematics, started from the chosen candidate) or ``lsq`` (this
    module's scipy least squares)."""
    if solver == "lsq":
        estimator = DenseEstimator(**options)
        estimator.name = "dense+lsq"
        return estimator
    if solver != "gtsam":
        raise ConfigError(f"dense solver {solver!r}: expected 'gtsam' or 'lsq'")
    from artpose.kinematics import GtsamJointSolver

    estimator = DenseEstimator(child_solver=GtsamJointSolver(), **options)
    estimator.name = "dense+gtsam"
    return estimator


def register_dense_keypoint() -> None:
    """Add the ``dense`` (= ``dense+gtsam``), ``dense+lsq`` and ``keypoint`` rows to the registry."""
    from functools import partial

    from artpose.registry import register_method

    text = "A-NCSH-style: FPFH correspondences, per-part RANSAC, joint-constrained refinement"
    register_method("dense+gtsam", partial(dense_estimator, "gtsam"), f"{text} by the GTSAM joint solve",
                    global_mode=True, family="dense")
    register_method("dense", partial(dense_estimator, "gtsam"), f"{text} by the GTSAM joint solve (= dense+gtsam)",
                    global_mode=True, family="dense")
    register_method("dense+lsq", partial(dense_estimator, "lsq"), f"{text} by scipy least squares",
                    global_mode=True, family="dense")

    def keypoint(**options):
        from baselines.keypoint import KeypointEstimator  # torch is imported only when used

        return KeypointEstimator(**options)

    register_method("keypoint", keypoint,
                    "OMAD-style: FPS keypoints with FPFH descriptors, torch joint optimisation of root and joints",
                    global_mode=True, family="keypoint")
