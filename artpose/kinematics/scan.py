"""Coarse scans of one joint's range with a chamfer cost, vectorised over the candidate states.

A wide range (a continuous knob, an oven door) traps a local search; scanning it first on a grid,
all candidates moved at once and matched with fixed KD-trees, gives the local solvers a start
inside the right basin. Distances are truncated so a few mislabelled points cannot dominate.
"""
from __future__ import annotations

import numpy as np

from artpose.geometry import NearestNeighbours, invert_pose, transform_points
from artpose.model import ArticulatedObject, Joint, JointType

__all__ = ["joint_candidates", "prior_state", "scan_joint", "whole_object_cost"]


def joint_candidates(joint: Joint, count: int) -> np.ndarray:
    """``count`` states covering the joint's range (a continuous joint's circle without repeat)."""
    lo, hi = joint.range
    if joint.type is JointType.CONTINUOUS or not joint.bounded:
        return np.linspace(-np.pi, np.pi, count, endpoint=False)
    return np.linspace(lo, hi, count)


def prior_state(joint: Joint) -> float:
    """The state assumed for a joint nothing observes: its range centre (0 when continuous)."""
    if joint.type is JointType.CONTINUOUS or not joint.bounded:
        return 0.0
    lo, hi = joint.range
    return 0.5 * (lo + hi)


def _camera_T_parts(model: ArticulatedObject, camera_T_root: np.ndarray, configurations: np.ndarray,
                    parts: list[int]) -> np.ndarray:
    """camera_T_part (K, len(parts), 4, 4) for K configurations (K, J)."""
    base_T = model.forward_kinematics(configurations)
    return np.stack([camera_T_root @ base_T[model.parts[p].frame_link] for p in parts], axis=1)


def scan_joint(model: ArticulatedObject, part: int, camera_T_root: np.ndarray, q: np.ndarray,
               model_points: list[np.ndarray], model_trees: list[NearestNeighbours | None],
               observed: list[np.ndarray], scored_parts: list[int], count: int, truncate: float,
               two_sided: bool = False, observed_trees: dict[int, NearestNeighbours] | None = None,
               candidates: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Costs (K,) of K candidate states of the joint moving ``part`` (other states from ``q``):
    mean truncated distance from each observed point of ``scored_parts`` to its part's model
    (target-to-source), plus with ``two_sided`` the model-to-observed mean (paper Eq. 3)."""
    joint = model.joints[model.parts[part].joint]
    j = model.joint_index[joint.name]
    states = joint_candidates(joint, count) if candidates is None else np.asarray(candidates, dtype=float)
    configurations = np.repeat(np.asarray(q, dtype=float)[None], len(states), axis=0)
    configurations[:, j] = states
    camera_T_part = _camera_T_parts(model, camera_T_root, configurations, scored_parts)
    costs = np.zeros(len(states))
    for s, p in enumerate(scored_parts):
        if model_trees[p] is None or len(observed[p]) == 0:
            continue
        in_part = transform_points(invert_pose(camera_T_part[:, s]), observed[p])  # (K, M, 3)
        dist = np.minimum(model_trees[p].query(in_part)[0], truncate)
        if two_sided:
            costs += dist.mean(axis=1)
            moved = transform_points(camera_T_part[:, s], model_points[p])  # (K, N, 3)
            tree = observed_trees[p] if observed_trees and p in observed_trees else NearestNeighbours(observed[p])
            costs += np.minimum(tree.query(moved)[0], truncate).mean(axis=1)
        else:
            costs += dist.sum(axis=1)
    if not two_sided:
        total = sum(len(observed[p]) for p in scored_parts if model_trees[p] is not None)
        costs /= max(total, 1)
    return states, costs


def whole_object_cost(model: ArticulatedObject, camera_T_root: np.ndarray, q: np.ndarray,
                      model_trees: list[NearestNeighbours | None], observed: list[np.ndarray],
                      truncate: float) -> float:
    """Mean truncated distance (metres) from every observed point to its part's model at (root, q)."""
    parts = [p for p in range(len(model.parts)) if model_trees[p] is not None and len(observed[p])]
    if not parts:
        return float("inf")
    camera_T_part = _camera_T_parts(model, camera_T_root, np.asarray(q, dtype=float)[None], parts)[0]
    total, count = 0.0, 0
    for s, p in enumerate(parts):
        in_part = transform_points(invert_pose(camera_T_part[s]), observed[p])
        total += float(np.minimum(model_trees[p].query(in_part)[0], truncate).sum())
        count += len(observed[p])
    return total / count
