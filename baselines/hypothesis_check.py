"""How well a root-pose hypothesis explains one observation with the whole object.

Every part counts: the joints are set by a coarse scan of each range (parents before children, each
scored on its subtree's observed points), then the score adds two terms, both fractions of the
object diagonal or of points:

- fit: the mean truncated distance from the observed points to their parts' models (the joint
  solve's cost; an unlabelled cloud: to the nearest part), over the diagonal;
- free space: the share of the model's camera-facing points that would have hidden an observed
  point, or been seen where nothing was observed (:class:`~artpose.kinematics.scan.FreeSpace`),
  times ``free_weight``. A box-shaped body fits its points as well turned half round; its door,
  handle or lid then lands where the camera saw through, which the fit alone does not tell.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from artpose.geometry import invert_pose, transform_points
from artpose.kinematics.samples import observed_by_part, part_samples, subsample
from artpose.kinematics.scan import FreeSpace, scan_joint
from artpose.kinematics.states import initial_states
from artpose.kinematics.tree import KinematicTree
from artpose.model import ArticulatedObject
from artpose.observation import Observation

__all__ = ["HypothesisCheck", "Verdict"]


@dataclass(frozen=True)
class Verdict:
    """The score of one (camera_T_root, joint states): ``score`` = ``fit`` + ``free_weight`` x
    ``free_space`` (lower is better); ``fit``: mean truncated distance over the diagonal;
    ``free_space``: share of camera-facing model points in seen-through space."""

    score: float
    fit: float
    free_space: float

    def as_dict(self) -> dict[str, float]:
        return {"cost": self.score, "fit": self.fit, "free_space": self.free_space}


class HypothesisCheck:
    """Scores root hypotheses of one observation (see the module docstring): ``points_per_part``
    observed points per part, ``model_points`` model points per part in the free-space term,
    ``scan_states`` states per joint scan, distances truncated at ``truncate`` of the diagonal,
    free space with a ``free_margin`` (fraction of the diagonal) depth tolerance."""

    def __init__(self, model: ArticulatedObject, observation: Observation, *, points_per_part: int = 128,
                 model_points: int = 200, scan_states: int = 12, truncate: float = 0.05, free_margin: float = 0.02,
                 free_weight: float = 0.05, seed: int = 0):
        self.model, self.tree = model, KinematicTree(model)
        self.samples = part_samples(model, 1500, seed)
        self.diagonal = model.diagonal
        self.truncate = truncate * self.diagonal
        self.scan_states, self.free_weight = scan_states, free_weight
        self.labelled = observation.labels is not None
        if self.labelled:
            self.observed = [subsample(o, points_per_part) for o in observed_by_part(model, observation)]
        else:
            self.observed = [subsample(observation.points, points_per_part * len(model.parts))]
        self.parts = [p for p in range(len(model.parts)) if self.samples.has_geometry(p)]
        # the samples' spacing per part: the side of the surface area each sample stands for
        self.spacing = [float(np.sqrt(part.mesh.triangle_areas.sum() / max(len(points), 1))) if len(points) else 0.0
                        for part, points in zip(model.parts, self.samples.points)]
        self.free_points = [subsample(self.samples.points[p], model_points) for p in range(len(model.parts))]
        self.free_normals = [subsample(self.samples.normals[p], model_points) for p in range(len(model.parts))]
        self.free_space = FreeSpace(observation.points, free_margin * self.diagonal)

    def joint_states(self, camera_T_root: np.ndarray) -> np.ndarray:
        """Joint states (J,) for the root at ``camera_T_root``: each joint's best state of a coarse
        scan, parents before children, scored on its subtree's observed points (prior states for
        unseen subtrees and unlabelled clouds)."""
        q = initial_states(self.model, None)
        if not self.labelled:
            return q
        trees = self.samples.trees
        for p in range(1, len(self.model.parts)):
            scored = [s for s in self.tree.subtree(p) if trees[s] is not None and len(self.observed[s])]
            if not scored:
                continue
            states, costs = scan_joint(self.model, p, camera_T_root, q, self.samples.points, trees, self.observed,
                                       scored, self.scan_states, self.truncate)
            q[self.tree.part_joint[p].joint_index] = states[int(np.argmin(costs))]
        return q

    def _distances(self, part: int, camera_T_part: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Distances (metres) of camera-frame ``points`` to the part's surface, from the nearest
        sample: along its normal, plus what lies beyond the samples' spacing along the tangent
        plane (so the sampling density sets no floor under a right fit), cut at the truncation."""
        local = transform_points(invert_pose(camera_T_part), points)
        dist, idx = self.samples.trees[part].query(local)
        offset = local - self.samples.points[part][idx]
        normal = np.abs(np.einsum("mi,mi->m", offset, self.samples.normals[part][idx]))
        tangent = np.sqrt(np.maximum(dist**2 - normal**2, 0.0))
        beyond = np.maximum(tangent - self.spacing[part], 0.0)
        return np.minimum(np.sqrt(normal**2 + beyond**2), self.truncate)

    def _fit(self, camera_T_part: list[np.ndarray]) -> float:
        """Mean truncated distance (metres) of the observed points to their parts' surfaces (an
        unlabelled cloud: to the nearest part's)."""
        if not self.labelled:
            return float(np.min([self._distances(p, camera_T_part[p], self.observed[0]) for p in self.parts],
                                axis=0).mean())
        total, count = 0.0, 0
        for p in self.parts:
            if len(self.observed[p]):
                total += float(self._distances(p, camera_T_part[p], self.observed[p]).sum())
                count += len(self.observed[p])
        return total / max(count, 1)

    def _seen_through(self, points: np.ndarray, normals: np.ndarray, k: int = 4) -> float:
        """Share of the camera-facing model points (N, 3), camera frame, that lie where the camera
        saw through: no observed ray within the free space's radius (seen against the background),
        or every one of the ``k`` nearest observed rays ending behind the point by more than the
        margin (it would have hidden them; the nearest ray alone misjudges depth edges)."""
        free = self.free_space
        ranges = np.linalg.norm(points, axis=1)
        directions = points / np.maximum(ranges, 1e-12)[:, None]
        facing = np.flatnonzero(np.einsum("ni,ni->n", normals, directions) < 0)
        if not len(facing):
            return 0.0
        dist, idx = free.tree.tree.query(directions[facing], k=k, distance_upper_bound=free.radius)
        hit = np.isfinite(dist)
        behind = free.ranges[np.minimum(idx, len(free.ranges) - 1)] > ranges[facing, None] + free.margin
        seen_through = ~hit.any(axis=1) | (behind | ~hit).all(axis=1)
        return float(seen_through.mean())

    def verdict(self, camera_T_root: np.ndarray, q: np.ndarray) -> Verdict:
        """The score of the object at (``camera_T_root``, ``q``)."""
        camera_T_part = self.tree.poses(camera_T_root, q)[0]
        fit = self._fit(camera_T_part) / self.diagonal
        points = np.concatenate([transform_points(camera_T_part[p], self.free_points[p]) for p in self.parts])
        normals = np.concatenate([self.free_normals[p] @ camera_T_part[p][:3, :3].T for p in self.parts])
        free = self._seen_through(points, normals)
        return Verdict(fit + self.free_weight * free, fit, free)

    def __repr__(self) -> str:
        return f"HypothesisCheck({self.model.name!r}, labelled={self.labelled}, free_weight={self.free_weight})"
