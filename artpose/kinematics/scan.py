"""Coarse scans of one joint's range with a chamfer cost, vectorised over the candidate states.

A wide range (a continuous knob, an oven door) traps a local search; scanning it first on a grid,
all candidates moved at once and matched with fixed KD-trees, gives the local solvers a start
inside the right basin. Distances are truncated so a few mislabelled points cannot dominate.
"""
from __future__ import annotations

from functools import cached_property

import numpy as np

from artpose.geometry import NearestNeighbours, invert_pose, transform_points, wrap_angle
from artpose.kinematics.tree import kinematic_tree
from artpose.model import ArticulatedObject, Joint

__all__ = ["joint_candidates", "prior_state", "scan_joint", "refine_scan", "whole_object_cost", "FreeSpace",
           "free_space_scan", "feasible_state"]


def joint_candidates(joint: Joint, count: int) -> np.ndarray:
    """``count`` states covering the joint's range (a continuous joint's circle without repeat; one
    state: the prior, :func:`prior_state`)."""
    if count == 1:
        return np.array([prior_state(joint)])
    if joint.is_circular:
        return np.linspace(-np.pi, np.pi, count, endpoint=False)
    lo, hi = joint.range
    return np.linspace(lo, hi, count)


def prior_state(joint: Joint) -> float:
    """The state assumed for a joint nothing observes: its range centre (0 when continuous)."""
    if joint.is_circular:
        return 0.0
    lo, hi = joint.range
    return 0.5 * (lo + hi)


def _truncated_distances(tree: NearestNeighbours, points: np.ndarray, truncate: float) -> np.ndarray:
    """min(distance to the nearest tree point, truncate) of each point (M, 3); only the points nearer
    than ``truncate`` to the box around the tree's points are looked up (at a wrong joint state most
    are not)."""
    if not np.isfinite(truncate):
        return tree.tree.query(points)[0]
    dist = np.full(len(points), float(truncate))
    near = np.flatnonzero(tree.box_distances(points) < truncate)
    if len(near):
        dist[near] = np.minimum(tree.tree.query(points[near], distance_upper_bound=truncate)[0], truncate)
    return dist


def scan_joint(model: ArticulatedObject, part: int, camera_T_root: np.ndarray, q: np.ndarray,
               model_points: list[np.ndarray], model_trees: list[NearestNeighbours | None],
               observed: list[np.ndarray], scored_parts: list[int], count: int, truncate: float,
               two_sided: bool = False, observed_trees: dict[int, NearestNeighbours] | None = None,
               candidates: np.ndarray | None = None,
               visibility: tuple[list[np.ndarray], "FreeSpace"] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Costs (K,) of K candidate states of the joint moving ``part`` (other states from ``q``):
    mean truncated distance from each observed point of ``scored_parts`` to its part's model
    (target-to-source), plus with ``two_sided`` the model-to-observed mean (paper Eq. 3).
    ``visibility`` (model normals per part, FreeSpace of the observation): the model-to-observed mean
    counts only the model points that could be seen at each state (:meth:`FreeSpace.visible`; all of
    them where none could)."""
    joint = model.joints[model.parts[part].joint]
    states = joint_candidates(joint, count) if candidates is None else np.asarray(candidates, dtype=float)
    camera_T_part = kinematic_tree(model).moved_poses(camera_T_root, q, part, states, scored_parts)
    costs = np.zeros(len(states))
    for s, p in enumerate(scored_parts):
        if model_trees[p] is None or len(observed[p]) == 0:
            continue
        part_T_camera = invert_pose(camera_T_part[:, s])
        in_part = observed[p][None] @ np.swapaxes(part_T_camera[:, :3, :3], 1, 2) + part_T_camera[:, None, :3, 3]
        dist = _truncated_distances(model_trees[p], in_part.reshape(-1, 3), truncate).reshape(in_part.shape[:2])  # (K, M)
        if two_sided:
            costs += dist.mean(axis=1)
            moved = transform_points(camera_T_part[:, s], model_points[p])  # (K, N, 3)
            tree = observed_trees[p] if observed_trees and p in observed_trees else NearestNeighbours(observed[p])
            to_observed = np.minimum(tree.query(moved)[0], truncate)  # (K, N)
            if visibility is not None:
                normals, free_space = visibility
                seen = free_space.visible(moved, np.einsum("kij,nj->kni", camera_T_part[:, s, :3, :3], normals[p]))
                seen[~seen.any(axis=1)] = True
                costs += (to_observed * seen).sum(axis=1) / seen.sum(axis=1)
            else:
                costs += to_observed.mean(axis=1)
        else:
            costs += dist.sum(axis=1)
    if not two_sided:
        total = sum(len(observed[p]) for p in scored_parts if model_trees[p] is not None)
        costs /= max(total, 1)
    return states, costs


def refine_scan(joint: Joint, states: np.ndarray, costs: np.ndarray, cost_of, minima: int = 3,
                substeps: int = 4, lowest: int = 0) -> tuple[float, float]:
    """Coarse to fine: around each of the ``minima`` lowest local minima of a coarse scan (and of its
    ``lowest`` lowest states, minima or not: a basin between two grid states on a slope shows no
    minimum), a finer grid of ``substeps`` states per coarse step (one step either side), all scored
    with one call of ``cost_of(states) -> costs``. Returns (best state, its cost). A narrow basin -- a
    wide door whose far edge moves a centimetre per degree -- is then not missed between grid points."""
    if len(states) < 2:
        return float(states[0]), float(costs[0])
    step = float(states[1] - states[0])
    circular = not joint.bounded and joint.is_angular
    left = np.roll(costs, 1) if circular else np.concatenate([[np.inf], costs[:-1]])
    right = np.roll(costs, -1) if circular else np.concatenate([costs[1:], [np.inf]])
    local = np.flatnonzero((costs <= left) & (costs <= right))
    local = local[np.argsort(costs[local])][:minima]
    if lowest > 0:
        local = np.union1d(local, np.argsort(costs, kind="stable")[:lowest])
    offsets = np.linspace(-step, step, 2 * substeps + 1)
    fine = (states[local][:, None] + offsets[None]).reshape(-1)
    if joint.bounded:
        fine = np.clip(fine, *joint.range)
    fine_costs = cost_of(fine)
    best = int(np.argmin(fine_costs))
    if fine_costs[best] < costs.min():
        return float(fine[best]), float(fine_costs[best])
    return float(states[int(np.argmin(costs))]), float(costs.min())


def whole_object_cost(model: ArticulatedObject, camera_T_root: np.ndarray, q: np.ndarray,
                      model_trees: list[NearestNeighbours | None], observed: list[np.ndarray],
                      truncate: float) -> float:
    """Mean truncated distance (metres) from every observed point to its part's model at (root, q)."""
    parts = [p for p in range(len(model.parts)) if model_trees[p] is not None and len(observed[p])]
    if not parts:
        return float("inf")
    camera_T_part = kinematic_tree(model).poses(camera_T_root, np.asarray(q, dtype=float))[0][parts]
    total, count = 0.0, 0
    for s, p in enumerate(parts):
        in_part = transform_points(invert_pose(camera_T_part[s]), observed[p])
        total += float(_truncated_distances(model_trees[p], in_part, truncate).sum())
        count += len(observed[p])
    return total / count


class FreeSpace:
    """What the camera saw along each ray: observed points as unit directions (a KD-tree) and
    ranges. A model point facing the camera in front of an observed point on its ray would have
    hidden it, and one on a ray where nothing was observed would have been seen against the
    background (the object is assumed inside the view), so a joint state that puts a part there
    is ruled out; it tells where an unseen part cannot be. The rays are built at the first query:
    a solver makes one per observation, and most observations have no part that needs it."""

    def __init__(self, points_camera: np.ndarray, margin: float):
        self.points_camera = np.asarray(points_camera, dtype=float)
        self.margin = margin

    @cached_property
    def ranges(self) -> np.ndarray:
        return np.linalg.norm(self.points_camera, axis=1)

    @cached_property
    def directions(self) -> np.ndarray:
        return self.points_camera / np.maximum(self.ranges, 1e-12)[:, None]

    @cached_property
    def tree(self) -> NearestNeighbours:
        return NearestNeighbours(self.directions)

    @cached_property
    def radius(self) -> float:
        """Twice the median angular spacing (unit-direction distance) of neighbouring observed rays."""
        if len(self.points_camera) < 2:
            return 2.0
        return 2.0 * float(np.median(self.tree.tree.query(self.directions, k=2)[0][:, 1]))

    def _rays(self, points_camera: np.ndarray, normals_camera: np.ndarray):
        """Per point (..., N): whether its normal faces the camera, its range, whether an observed
        point lies on its ray, and that observed point's range."""
        ranges = np.linalg.norm(points_camera, axis=-1)
        directions = points_camera / np.maximum(ranges, 1e-12)[..., None]
        facing = np.einsum("...ni,...ni->...n", normals_camera, directions) < 0
        dist, idx = self.tree.tree.query(directions.reshape(-1, 3), distance_upper_bound=self.radius)
        hit = np.isfinite(dist).reshape(ranges.shape)
        idx = np.minimum(idx, len(self.ranges) - 1).reshape(ranges.shape)
        return facing, ranges, hit, self.ranges[idx]

    def visible(self, points_camera: np.ndarray, normals_camera: np.ndarray) -> np.ndarray:
        """Whether each point (..., N, 3) could be seen: its normal faces the camera and no observed
        point on its ray lies in front of it by more than ``margin`` (a drawer box's wall behind its
        front panel, the far side of a door)."""
        facing, ranges, hit, observed = self._rays(points_camera, normals_camera)
        return facing & ~(hit & (observed < ranges - self.margin))

    def violations(self, points_camera: np.ndarray, normals_camera: np.ndarray) -> np.ndarray:
        """Fraction (...,) of the camera-facing points (..., N, 3) that lie in front of an observed
        point on their ray (by more than ``margin``)."""
        facing, ranges, hit, observed = self._rays(points_camera, normals_camera)
        # seen against the background (nothing observed on the ray), or hiding an observed point
        seen = facing & (~hit | (ranges < observed - self.margin))
        return seen.sum(axis=-1) / np.maximum(facing.sum(axis=-1), 1)


def free_space_scan(model: ArticulatedObject, part: int, camera_T_root: np.ndarray, q: np.ndarray,
                    states: np.ndarray, model_points: list[np.ndarray], model_normals: list[np.ndarray],
                    parts: list[int], free_space: FreeSpace) -> np.ndarray:
    """Free-space violations (K,) of K states of the joint moving ``part``, over ``parts``' models."""
    camera_T_part = kinematic_tree(model).moved_poses(camera_T_root, q, part, states, parts)
    moved = np.concatenate([transform_points(camera_T_part[:, s], model_points[p]) for s, p in enumerate(parts)], axis=1)
    normals = np.concatenate([np.einsum("kij,nj->kni", camera_T_part[:, s, :3, :3], model_normals[p])
                              for s, p in enumerate(parts)], axis=1)
    return free_space.violations(moved, normals)


def feasible_state(states: np.ndarray, violations: np.ndarray, tolerance: float = 0.02,
                   circular: bool = False) -> float:
    """The state a part nothing (or little) sees most likely has: among the states whose
    violations are within ``tolerance`` of the least, the one nearest their midpoint. ``circular``
    (a continuous joint's angles): the midpoint is their circular mean, and nearness is the angle
    between, so allowed states on both sides of +-pi centre on pi, not on one edge."""
    ok = states[np.flatnonzero(violations <= violations.min() + tolerance)]
    if not circular:
        mid = 0.5 * (ok.min() + ok.max())
        return float(ok[np.argmin(np.abs(ok - mid))])
    mid = np.arctan2(np.sin(ok).sum(), np.cos(ok).sum())
    return float(ok[np.argmin(np.abs(wrap_angle(ok - mid)))])
