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
from scipy.optimize import least_squares

from artpose.errors import ConfigError, ObservationError
from artpose.geometry import (NearestNeighbours, axis_angle_matrix, batched_chamfer, invert_pose,
                              make_pose, rotation_error_deg, rotvec_to_matrix, transform_points, wrap_angle)
from artpose.model import ArticulatedObject, Joint, JointType
from artpose.observation import Observation
from artpose.pipeline import Estimate
from baselines.dense_features import (PartCloud, _configure, describe, feature_matches, model_features,
                                      observed_parts, ransac_rigid)

__all__ = ["DenseConfig", "DenseEstimator", "PartFit", "joint_state_from_relative_pose",
           "KinematicFit", "dense_estimator", "register_dense_keypoint"]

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


@dataclass
class PartFit:
    """RANSAC outcome of one part: camera_T_part (None when the part could not be fitted),
    fitness (fraction of its correspondences that are RANSAC inliers; higher is better) and the
    number of correspondences it was drawn from."""

    camera_T_part: np.ndarray | None
    fitness: float = 0.0
    correspondences: int = 0

    def __repr__(self) -> str:
        return f"PartFit(fitted={self.camera_T_part is not None}, fitness={self.fitness:.3f}, correspondences={self.correspondences})"


def joint_offset(model: ArticulatedObject, joint: Joint) -> np.ndarray:
    """parentpart_T_joint: the joint frame in the frame of the part its parent link belongs to."""
    return model.frame_T_link[joint.parent] @ joint.parent_T_joint


def joint_state_from_relative_pose(joint: Joint, joint_T_child: np.ndarray) -> float:
    """The state of ``joint`` closest to a measured joint_T_child (4x4): the rotation about the
    axis that best matches the measured rotation (revolute, continuous), or the translation
    projected on the axis (prismatic), clipped to the limits. An angle is taken modulo 2 pi: the
    turn inside the limits (which may reach beyond +-pi), else the limit nearer on the circle."""
    if joint.is_angular:
        axis = joint.axis
        k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        rotation = joint_T_child[:3, :3]
        # maximise trace(R(theta)^T R) = const + sin(theta) <K, R> + cos(theta) (a'Ra - tr R)
        value = float(np.arctan2(np.sum(k * rotation), np.trace(rotation) - axis @ rotation @ axis))
        if joint.bounded:
            lo, hi = joint.range
            turned = value + 2 * np.pi * np.ceil((lo - value) / (2 * np.pi))  # the first turn at or above lo
            if turned <= hi:
                return float(turned)
            gap = [abs(float(wrap_angle(value - limit))) for limit in (lo, hi)]
            return float(lo if gap[0] <= gap[1] else hi)
        return value
    elif joint.type is JointType.PRISMATIC:
        value = float(joint.axis @ joint_T_child[:3, 3])
    else:
        value = 0.0
    return float(joint.clip(value))


def _default_state(joint: Joint) -> float:
    return float(joint.clip(0.0))


def _joint_grid(joint: Joint, n: int) -> np.ndarray:
    lo, hi = joint.range
    if joint.type is JointType.CONTINUOUS or not joint.bounded:
        return np.linspace(lo, hi, n, endpoint=False)
    return np.linspace(lo, hi, n)


class KinematicFit:
    """Observed points and model part samples of one object, with the chamfer-type cost that ranks
    candidates, the per-joint state search and the joint-constrained least squares."""

    point_weight = 0.05  # weight of the point-to-point residuals beside the point-to-plane ones
    max_nfev = 30  # residual evaluations per least-squares round

    def __init__(self, model: ArticulatedObject, observed: list[np.ndarray], samples: list[np.ndarray],
                 scale_m: float, max_points: int = 1500, seed: int = 0, normals: list[np.ndarray] | None = None):
        self.model = model
        self.normals = normals
        self.scale_m = scale_m
        rng = np.random.default_rng(seed)
        self.observed: list[np.ndarray] = []
        total = sum(len(o) for o, s in zip(observed, samples) if len(s))
        keep = min(1.0, max_points / max(total, 1))
        for obs, sample in zip(observed, samples):
            if not len(sample):
                obs = obs[:0]
            if keep < 1.0 and len(obs):
                obs = obs[rng.random(len(obs)) < keep]
            self.observed.append(obs)
        self.trees = [NearestNeighbours(s) if len(s) else None for s in samples]
        self.obs_trees = [NearestNeighbours(o) if len(o) else None for o in self.observed]
        self.observed_parts = [i for i, o in enumerate(self.observed) if len(o)]
        self.offsets = {j.name: joint_offset(model, j) for j in model.movable_joints}

    # -------------------------------------------------------------- poses
    def part_poses(self, camera_T_root: np.ndarray, q: np.ndarray) -> np.ndarray:
        """camera_T_part (P, 4, 4) for every part."""
        return camera_T_root @ np.stack(self.model.part_poses(q))

    def cost(self, camera_T_root: np.ndarray, q: np.ndarray, truncate: float = 0.1) -> float:
        """Mean distance (metres) of every observed point to its part's model surface at the pose,
        each distance truncated at ``truncate`` x scale; lower is better."""
        poses = self.part_poses(camera_T_root, q)
        total, count = 0.0, 0
        for p in self.observed_parts:
            local = transform_points(invert_pose(poses[p]), self.observed[p])
            dist = self.trees[p].query(local)[0]
            total += np.minimum(dist, truncate * self.scale_m).sum()
            count += len(dist)
        return total / max(count, 1)

    # -------------------------------------------------------------- joint states
    def solve_joints(self, camera_T_root: np.ndarray, fits: list[PartFit] | None, grid: int) -> np.ndarray:
        """Joint states part by part from the root outwards: the child's rigid fit projected on its
        joint, competing with ``grid`` states over the range; the lowest chamfer of the child's
        observed points wins. Unseen parts keep the clipped zero state."""
        model = self.model
        q = np.array([_default_state(j) for j in model.movable_joints])
        camera_T_part = [None] * len(model.parts)
        camera_T_part[0] = camera_T_root
        for part in model.parts[1:]:
            joint = model.joints[part.joint]
            j = model.joint_index[joint.name]
            camera_T_joint = camera_T_part[model.parent_part(part)] @ self.offsets[joint.name]
            candidates = [q[j]]
            if fits is not None and fits[part.index].camera_T_part is not None:
                candidates.append(joint_state_from_relative_pose(
                    joint, invert_pose(camera_T_joint) @ fits[part.index].camera_T_part))
            if self._has_evidence(part.index):
                candidates = np.concatenate([candidates, _joint_grid(joint, grid)])
                costs = self._joint_costs(part.index, camera_T_joint, joint, candidates)
                q[j] = candidates[int(np.argmin(costs))]
            else:
                q[j] = candidates[-1]
            camera_T_part[part.index] = camera_T_joint @ joint.motion(q[j])
        return q

    def _has_evidence(self, part_index: int) -> bool:
        """Whether the part or a part hanging from it has observed points."""
        if self.obs_trees[part_index] is not None:
            return True
        return any(p.joint is not None and self.model.parent_part(p) == part_index and self._has_evidence(p.index)
                   for p in self.model.parts)

    def _joint_costs(self, part_index: int, camera_T_joint: np.ndarray, joint: Joint, states: np.ndarray) -> np.ndarray:
        poses = camera_T_joint @ joint.motion(states)  # (K, 4, 4) camera_T_part
        if self.obs_trees[part_index] is not None:
            return batched_chamfer(self.trees[part_index], self.obs_trees[part_index], poses)
        # a part without geometry (a helper link): judge it by its observed children at zero state
        costs = np.zeros(len(states))
        for child in self.model.parts:
            if child.joint is None or self.model.parent_part(child) != part_index or self.obs_trees[child.index] is None:
                continue
            cj = self.model.joints[child.joint]
            child_poses = poses @ self.offsets[cj.name] @ cj.motion(_default_state(cj))
            costs += batched_chamfer(self.trees[child.index], self.obs_trees[child.index], child_poses)
        return costs

    # -------------------------------------------------------------- joint-constrained refinement
    def refine(self, camera_T_root: np.ndarray, q: np.ndarray, rounds: int, robust_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Root pose and joint states fitted to all observed points together: point-to-plane
        residuals (plus a small point-to-point term that keeps flat parts from sliding) to the
        nearest model point, re-associated each round; soft-L1 loss of scale ``robust_m`` metres,
        joint limits as bounds."""
        model = self.model
        joints = model.movable_joints
        lower = np.array([j.range[0] if j.bounded else -np.inf for j in joints])
        upper = np.array([j.range[1] if j.bounded else np.inf for j in joints])
        circular = np.array([j.is_circular for j in joints], dtype=bool)
        span = np.where(np.isfinite(upper - lower), upper - lower, 1.0)
        lower_b, upper_b = lower - 1e-9 * span, upper + 1e-9 * span
        lower_b[lower_b == upper_b] -= 1e-9
        parts = self.observed_parts
        if not parts or rounds == 0:
            return camera_T_root, q
        points = np.concatenate([self.observed[p] for p in parts])
        labelled = np.concatenate([np.full(len(self.observed[p]), p) for p in parts])
        geometric = [i for i, tree in enumerate(self.trees) if tree is not None]
        root, q = camera_T_root.copy(), np.clip(q, lower, upper)
        for _ in range(rounds):
            # each point goes to the nearest part surface at the current estimate: labels near
            # part boundaries are unreliable (flipped), geometry decides there
            part_T_camera = invert_pose(self.part_poses(root, q))
            dist = np.full((len(geometric), len(points)), np.inf)
            nearest = np.zeros((len(geometric), len(points)), dtype=np.int64)
            for k, p in enumerate(geometric):
                local = transform_points(part_T_camera[p], points)
                dist[k], nearest[k] = self.trees[p].query(local)
            own = np.array([geometric.index(p) for p in labelled])
            best = np.argmin(dist, axis=0)
            # a point keeps its label unless another part is clearly nearer (half a voxel)
            keep = dist[own, np.arange(len(points))] <= dist[best, np.arange(len(points))] + 0.5 * robust_m
            choice = np.where(keep, own, best)
            part_idx = np.array(geometric)[choice]
            index = nearest[choice, np.arange(len(points))]
            matched = np.empty_like(points)
            normal = np.zeros_like(points)
            for p in np.unique(part_idx):
                sel = part_idx == p
                matched[sel] = self.trees[p].points[index[sel]]
                if self.normals is not None:
                    normal[sel] = self.normals[p][index[sel]]

            def residuals(x: np.ndarray) -> np.ndarray:
                pose = make_pose(rotvec_to_matrix(x[:3]) @ root[:3, :3], root[:3, 3] + x[3:6] * self.scale_m)
                camera_T = self.part_poses(pose, x[6:])[part_idx]
                gap = np.einsum("nij,nj->ni", camera_T[:, :3, :3], matched) + camera_T[:, :3, 3] - points
                plane = np.einsum("ni,ni->n", np.einsum("nij,nj->ni", camera_T[:, :3, :3], normal), gap)
                return np.concatenate([plane, self.point_weight * gap.ravel()])

            x0 = np.concatenate([np.zeros(6), q])
            lb = np.concatenate([np.full(6, -np.inf), lower_b])
            ub = np.concatenate([np.full(6, np.inf), upper_b])
            sol = least_squares(residuals, x0, bounds=(lb, ub), loss="soft_l1", f_scale=robust_m,
                                max_nfev=self.max_nfev, x_scale="jac")
            x = sol.x
            root = make_pose(rotvec_to_matrix(x[:3]) @ root[:3, :3], root[:3, 3] + x[3:6] * self.scale_m)
            step = np.abs(x - x0)
            q = np.clip(x[6:], lower, upper)
            q[circular] = wrap_angle(q[circular])  # continuous joints back to [-pi, pi)
            if step[:3].max() < 1e-4 and step[3:6].max() < 1e-4 and (len(q) == 0 or step[6:].max() < 1e-4):
                break
        return root, q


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
        q0 = np.array([_default_state(j) for j in model.movable_joints])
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
