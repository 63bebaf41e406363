"""Root-part registration problems: what an episode registers, loaded from a benchmark split, with
the refine protocol's initial poses and the errors of final poses."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from artpose.geometry import bounding_box_diagonal

__all__ = ["Problem", "problems_from_split", "perturbed_inits", "pose_errors"]


@dataclass
class Problem:
    """One root-part registration. ``diagonal`` (metres, the source's bounding-box diagonal) scales
    the network's inputs and the step sizes; ``object_diagonal`` (metres, the whole object's) scales
    training perturbations and reported translation errors, as the refine protocol does."""

    source: np.ndarray
    target: np.ndarray
    target_T_source: np.ndarray | None = None
    diagonal: float = 0.0
    object_diagonal: float = 0.0
    name: str = ""
    category: str = ""
    source_normals: np.ndarray | None = None
    """unit normals (N, 3) of the source points (their mesh triangles'), or None."""

    def __post_init__(self) -> None:
        if not self.diagonal:
            self.diagonal = max(bounding_box_diagonal(self.source), 1e-6)
        if not self.object_diagonal:
            self.object_diagonal = self.diagonal


def problems_from_split(split_dir, split: str = "train", categories=None, exclude_categories=(),
                        num_source: int = 1024, min_target: int = 32, limit: int = 0) -> list[Problem]:
    """Root-part problems of a benchmark split (artpose.data): source sampled on the root part's
    mesh (seeded by the case's position), target = the observed points labelled with root links."""
    from artpose.data import load_split

    problems = []
    for index, case in enumerate(load_split(split_dir, split=split, categories=categories)):
        if case.category in exclude_categories:
            continue
        model = case.load_model()
        observation = case.load_observation()
        truth = case.load_ground_truth()
        root = model.root_part
        source, normals = root.mesh.sample_with_normals(num_source, np.random.default_rng(index))
        labels = [observation.link_names.index(n) for n in root.links if n in observation.link_names]
        target = observation.points[np.isin(observation.labels, labels)]
        if len(source) == 0 or len(target) < min_target:
            continue
        problems.append(Problem(source, target, np.asarray(truth.camera_T_link[root.frame_link], dtype=float),
                                object_diagonal=model.diagonal, name=case.id, category=case.category,
                                source_normals=normals))
        if limit and len(problems) >= limit:
            break
    return problems


def perturbed_inits(problems: list[Problem], rng: np.random.Generator, max_angle_deg: float,
                    max_translation_frac: float) -> list[np.ndarray]:
    """Initial poses like the refine protocol's: the truth turned by <= max_angle and shifted by
    <= max_translation_frac x object diagonal."""
    from artpose.geometry import perturb_pose

    return [perturb_pose(p.target_T_source, rng, np.radians(max_angle_deg), max_translation_frac * p.object_diagonal)
            for p in problems]


def pose_errors(problems: list[Problem], poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Rotation errors (degrees) and translation errors (fraction of the object diagonal)."""
    from artpose.geometry import rotation_error_deg

    rot = np.array([float(rotation_error_deg(p.target_T_source, q)) for p, q in zip(problems, poses)])
    trans = np.array([np.linalg.norm(p.target_T_source[:3, 3] - q[:3, 3]) / p.object_diagonal
                      for p, q in zip(problems, poses)])
    return rot, trans
