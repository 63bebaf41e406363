"""Model-side data the child solvers share: surface samples with normals per part, their KD-trees
(cached per model object), and the observed points split by part."""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from artpose.geometry import NearestNeighbours
from artpose.model import ArticulatedObject
from artpose.observation import Observation

__all__ = ["PartSamples", "part_samples", "observed_by_part", "subsample"]


@dataclass
class PartSamples:
    """Per part (in part order): points (N, 3) and normals (N, 3) in the part frame, a KD-tree
    (None for parts without geometry)."""

    points: list[np.ndarray]
    normals: list[np.ndarray]
    trees: list[NearestNeighbours | None]

    def has_geometry(self, part: int) -> bool:
        return self.trees[part] is not None


_CACHE: "weakref.WeakKeyDictionary[ArticulatedObject, dict]" = weakref.WeakKeyDictionary()


def part_samples(model: ArticulatedObject, n_per_part: int = 1500, seed: int = 0) -> PartSamples:
    """Seeded surface samples of every part, cached on the model object."""
    per_model = _CACHE.setdefault(model, {})
    key = (n_per_part, seed)
    if key not in per_model:
        rng = np.random.default_rng(seed)
        points, normals, trees = [], [], []
        for part in model.parts:
            p, n = part.mesh.sample_with_normals(n_per_part, rng)
            points.append(p)
            normals.append(n)
            trees.append(NearestNeighbours(p) if len(p) else None)
        per_model[key] = PartSamples(points, normals, trees)
    return per_model[key]


def observed_by_part(model: ArticulatedObject, observation: Observation) -> list[np.ndarray]:
    """The observed camera-frame points of every part (a part gathers the points of its links);
    raises ObservationError when the points carry no labels."""
    observation.require_labels("splitting the observed points by part")
    part_of_label = np.array([model.part_of_link.get(name, -1) for name in observation.link_names], dtype=int)
    point_part = part_of_label[observation.labels] if len(observation.link_names) else np.zeros(0, int)
    return [observation.points[point_part == p] for p in range(len(model.parts))]


def subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` of ``points``, evenly strided (deterministic)."""
    if len(points) <= max_points:
        return points
    idx = np.linspace(0, len(points) - 1, max_points).round().astype(int)
    return points[idx]
