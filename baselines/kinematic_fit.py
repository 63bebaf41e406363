"""The kinematic fit shared by the dense and keypoint rows: one object's observed points and model
part samples, the chamfer-type cost that ranks root candidates (metres), the per-joint state
search from the root outwards and the joint-constrained least squares of root pose and joint
states; with the RANSAC outcome of one part (:class:`PartFit`) and the joint state read off a
measured relative pose."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from artpose.geometry import (NearestNeighbours, batched_chamfer, invert_pose, make_pose, rotvec_to_matrix,
                              transform_points, wrap_angle)
from artpose.model import ArticulatedObject, Joint, JointType

__all__ = ["KinematicFit", "PartFit", "default_state", "joint_offset", "joint_state_from_relative_pose"]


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


def default_state(joint: Joint) -> float:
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
        q = np.array([default_state(j) for j in model.movable_joints])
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
            child_poses = poses @ self.offsets[cj.name] @ cj.motion(default_state(cj))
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
