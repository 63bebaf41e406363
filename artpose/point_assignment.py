"""Part labels for an unlabelled observation: every observed point goes to the part whose model
surface, posed at the current estimate, lies nearest, or to none (an outlier) beyond a distance.

An :class:`~artpose.pipeline.Estimator` given points without labels alternates this assignment
with its usual root registration and joint solve (:func:`assigned_observation` turns an
assignment into the labelled observation those steps take). Distances in metres, points in the
camera frame.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from artpose.geometry import invert_pose, transform_points
from artpose.model import ArticulatedObject
from artpose.observation import Observation

__all__ = ["PointAssignment", "assign_points", "assigned_observation", "surface_distance"]

#: part index of a point assigned to no part (an outlier)
OUTLIER = -1


@dataclass
class PointAssignment:
    """part: (M,) int, the model part (index into ``model.parts``) of every observed point, in
    input order, or -1 for an outlier; distance: (M,) metres from each point to the nearest
    surface of its part (:func:`surface_distance`; for an outlier to the nearest part's, inf beyond reach)."""

    part: np.ndarray
    distance: np.ndarray

    @property
    def inliers(self) -> np.ndarray:
        """(M,) bool: the points assigned to a part."""
        return self.part != OUTLIER

    def point_links(self, model: ArticulatedObject) -> list[str | None]:
        """For every point, in input order, its part's frame link, or None for an outlier."""
        frames = [part.frame_link for part in model.parts]
        return [frames[p] if p != OUTLIER else None for p in self.part.tolist()]

    def changed(self, other: "PointAssignment") -> float:
        """Share of points whose part differs from ``other``'s."""
        return float(np.mean(self.part != other.part)) if len(self.part) else 0.0

    def within(self, max_distance: float) -> "PointAssignment":
        """This assignment with the points farther than ``max_distance`` metres made outliers."""
        return PointAssignment(np.where(self.distance > max_distance, OUTLIER, self.part), self.distance)


def surface_distance(tree, normals: np.ndarray, local: np.ndarray, slack: float,
                     bound: float = np.inf) -> np.ndarray:
    """Distance (metres) of ``local`` (N, 3, part frame) to a part's surface as its samples
    (``tree``, a :class:`~artpose.geometry.NearestNeighbours` over them, their unit ``normals``)
    tell it: the distance to the nearest sample's tangent plane, plus the part of the distance
    along that plane beyond ``slack`` (about the sample spacing, so that the gaps between samples
    do not count, and points beyond the surface's edge do). Points farther than ``bound`` metres
    from every sample get inf (their distance exceeds ``bound - slack``)."""
    dist, idx = tree.tree.query(local, distance_upper_bound=bound)
    out = np.full(len(local), np.inf)
    near = np.isfinite(dist)
    dist, idx, local = dist[near], idx[near], local[near]
    offset = local - tree.points[idx]
    normal = np.abs(np.einsum("ij,ij->i", normals[idx], offset))
    tangential = np.sqrt(np.maximum(dist**2 - normal**2, 0.0))
    out[near] = np.sqrt(normal**2 + np.maximum(tangential - slack, 0.0) ** 2)
    return out


def assign_points(points: np.ndarray, samples, camera_T_part: list[np.ndarray], max_distance: float,
                  slack: float, min_points: int = 0) -> PointAssignment:
    """Assign every point of ``points`` (M, 3), camera frame, to the part whose model surface
    (``samples``: :class:`~artpose.kinematics.samples.PartSamples`, part frames, posed by
    ``camera_T_part``, 4x4 per part) is nearest by :func:`surface_distance` (``slack`` metres);
    a point farther than ``max_distance`` metres from every part is an outlier, and so are the
    points of a part that gets fewer than ``min_points`` (a few points near a part's surface say
    less than none: an unseen part is placed by free space). Parts without geometry get no points."""
    best = np.full(len(points), np.inf)
    part = np.full(len(points), OUTLIER, dtype=np.int64)
    for p, tree in enumerate(samples.trees):
        if tree is None:
            continue
        local = transform_points(invert_pose(camera_T_part[p]), points)
        # a point farther than max_distance + slack from every sample is farther than max_distance
        dist = surface_distance(tree, samples.normals[p], local, slack, max_distance + slack)
        closer = dist < best
        best[closer], part[closer] = dist[closer], p
    part[best > max_distance] = OUTLIER
    counts = np.bincount(part[part != OUTLIER], minlength=len(samples.trees))
    part[np.isin(part, np.flatnonzero(counts < min_points))] = OUTLIER
    return PointAssignment(part, best)


def assigned_observation(model: ArticulatedObject, observation: Observation, assignment: PointAssignment,
                         init_root_pose: np.ndarray | None) -> Observation:
    """The assigned points of ``observation`` labelled with their parts' frame links (outliers
    left out), carrying ``init_root_pose`` (and the observation's ``up`` and ``model_up``)."""
    keep = assignment.inliers
    names = [part.frame_link for part in model.parts]
    return replace(observation, points=observation.points[keep], labels=assignment.part[keep], link_names=names,
                   init_root_pose=init_root_pose)
