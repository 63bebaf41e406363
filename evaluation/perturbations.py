"""The robustness curves' perturbations: each case re-rendered without noise from its ground-truth
camera and joint state (a camera of twice the benchmark's resolution, so up to 16k points are
there to take), then degraded along one axis at a time:

- ``depth_noise``: Gaussian noise along each ray, std as a fraction of the object diagonal;
- ``outliers``: a share of the points replaced by points uniform in the object's box grown by 10 %
  of the diagonal, labelled like their nearest surface point (what a segmenter would do);
- ``boundary_flips``: a share of all points, those nearest to another part, take that part's label;
- ``random_flips``: a share of all points, drawn at random, take another observed link's label;
- ``occlusion``: the share of the cloud beyond a random plane (normal across the view) is cut away;
- ``points``: the clean cloud subsampled to N points (64 .. 16k; fewer when fewer pixels hit);
- ``init_error``: the initial root pose off by exactly this many degrees (about a random axis) and
  2.5 % of the diagonal; every other axis uses the refine protocol's init (up to 30 deg, 5 %);
- ``combined``: outliers and random label flips together (level 1 = 20 % outliers + 10 % flips).

Level 0 of the noise axes is the clean observation (2048 points). Randomness derives from
(seed, case id, axis, level) only.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from artpose.errors import ConfigError
from artpose.geometry import axis_angle_matrix
from artpose.observation import GroundTruth, Observation

__all__ = ["AXES", "AXIS_UNITS", "CLEAN_POINTS", "Perturbation", "clean_render", "perturb"]

#: default levels per axis (level 0 of a noise axis is the clean observation)
AXES: dict[str, tuple[float, ...]] = {
    "depth_noise": (0.0, 0.005, 0.01, 0.02),
    "outliers": (0.0, 0.1, 0.25, 0.5),
    "boundary_flips": (0.0, 0.1, 0.2, 0.3),
    "random_flips": (0.0, 0.1, 0.2, 0.3),
    "occlusion": (0.0, 0.2, 0.4, 0.6),
    "points": (64, 256, 1024, 2048, 4096, 16384),
    "init_error": (0.0, 15.0, 45.0, 90.0),
    "combined": (0.0, 1.0),
}
AXIS_UNITS = {
    "depth_noise": "depth noise std (fraction of diagonal)", "outliers": "outlier fraction",
    "boundary_flips": "label flips near part boundaries (fraction of points)",
    "random_flips": "random label flips (fraction of points)", "occlusion": "fraction cut away by a plane",
    "points": "points in the cloud", "init_error": "initial rotation error (deg)",
    "combined": "x (20 % outliers + 10 % random flips)",
}
CLEAN_POINTS = 2048
#: hi-res camera of the clean re-render (the benchmark's camera at twice the resolution)
_CAMERA = dict(width=640, height=480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)
_MAX_POINTS = 16384


@dataclass(frozen=True)
class Perturbation:
    """One point of one curve: an axis and its level."""

    axis: str
    level: float

    def __post_init__(self) -> None:
        if self.axis not in AXES:
            raise ConfigError(f"axis {self.axis!r}: expected one of {', '.join(AXES)}")

    @property
    def is_clean(self) -> bool:
        return self.axis not in ("points", "init_error") and self.level == 0

    def key(self) -> str:
        return "clean" if self.is_clean else f"{self.axis}={self.level:g}"


def _rng(seed: int, case_id: str, what: str) -> np.random.Generator:
    from evaluation.protocols import case_rng

    return case_rng(seed, f"{case_id}/{what}")


def clean_render(model: Any, truth: GroundTruth, seed: int, case_id: str) -> Observation:
    """The case re-rendered without noise (up to 16k points) from its true camera and joint state."""
    from artpose.render import Camera, RenderNoise, render

    camera_T_base = np.asarray(truth.meta["camera_T_base"], dtype=float) if "camera_T_base" in truth.meta else \
        truth.camera_T_link[model.root_link] @ np.linalg.inv(model.forward_kinematics(None)[model.root_link])
    q = np.array([truth.joints[n] for n in model.joint_names], dtype=float)
    rendered = render(model, q, camera_T_base, Camera(**_CAMERA), _rng(seed, case_id, "render"), RenderNoise.none(),
                      max_points=_MAX_POINTS)
    return rendered.observation


def _subsample(obs: Observation, n: int, rng: np.random.Generator) -> Observation:
    if len(obs.points) <= n:
        return obs
    keep = np.sort(rng.choice(len(obs.points), size=n, replace=False))
    return replace(obs, points=obs.points[keep], labels=obs.labels[keep])


def _add_outliers(obs: Observation, fraction: float, diagonal: float, rng: np.random.Generator) -> Observation:
    from scipy.spatial import cKDTree

    n_out = int(round(fraction * len(obs.points)))
    if n_out == 0:
        return obs
    keep = np.sort(rng.choice(len(obs.points), size=len(obs.points) - n_out, replace=False))
    points, labels = obs.points[keep], obs.labels[keep]
    lo, hi = points.min(0) - 0.1 * diagonal, points.max(0) + 0.1 * diagonal
    outliers = rng.uniform(lo, hi, size=(n_out, 3))
    nearest = cKDTree(points).query(outliers)[1]
    return replace(obs, points=np.concatenate([points, outliers]), labels=np.concatenate([labels, labels[nearest]]))


def _part_labels(model: Any, obs: Observation) -> np.ndarray:
    part_of = np.array([model.part_of_link.get(n, -1) for n in obs.link_names])
    return part_of[obs.labels]


def _boundary_flips(model: Any, obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    """The ``fraction`` of all points nearest to another part take the label of that nearest point."""
    from scipy.spatial import cKDTree

    n_flip = int(round(fraction * len(obs.points)))
    parts = _part_labels(model, obs)
    if n_flip == 0 or len(np.unique(parts)) < 2:
        return obs
    distance = np.full(len(obs.points), np.inf)
    source = np.zeros(len(obs.points), dtype=np.int64)
    for part in np.unique(parts):
        mine, others = np.flatnonzero(parts == part), np.flatnonzero(parts != part)
        d, i = cKDTree(obs.points[others]).query(obs.points[mine])
        distance[mine], source[mine] = d, others[i]
    # ties broken at random, so equal distances do not favour one part
    order = np.lexsort((rng.random(len(distance)), distance))[:n_flip]
    labels = obs.labels.copy()
    labels[order] = obs.labels[source[order]]
    return replace(obs, labels=labels)


def _random_flips(obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    present = np.unique(obs.labels)
    n_flip = int(round(fraction * len(obs.points)))
    if n_flip == 0 or len(present) < 2:
        return obs
    which = rng.choice(len(obs.points), size=n_flip, replace=False)
    # another present label: shift the label's index among the present ones by 1..k-1
    index = np.searchsorted(present, obs.labels[which])
    shift = rng.integers(1, len(present), size=n_flip)
    labels = obs.labels.copy()
    labels[which] = present[(index + shift) % len(present)]
    return replace(obs, labels=labels)


def _occlude(obs: Observation, fraction: float, rng: np.random.Generator) -> Observation:
    if fraction <= 0:
        return obs
    angle = rng.uniform(0, 2 * np.pi)
    normal = np.array([np.cos(angle), np.sin(angle), 0.0])  # across the view (camera z is the ray)
    side = obs.points @ normal
    keep = side <= np.quantile(side, 1.0 - fraction)
    return replace(obs, points=obs.points[keep], labels=obs.labels[keep])


def _init_pose(camera_T_root: np.ndarray, angle_deg: float, diagonal: float, rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    rotation = axis_angle_matrix(axis / np.linalg.norm(axis), np.radians(angle_deg))
    offset = 0.025 * diagonal * direction / np.linalg.norm(direction)
    # the error is applied about the root's own origin: rotate in place, then shift
    pose = camera_T_root.copy()
    pose[:3, :3] = rotation @ camera_T_root[:3, :3]
    pose[:3, 3] = camera_T_root[:3, 3] + offset
    return pose


def perturb(model: Any, clean_hi: Observation, truth: GroundTruth, perturbation: Perturbation, seed: int,
            case_id: str, diagonal: float) -> Observation:
    """The observation a method sees at one point of one curve (init pose included)."""
    from evaluation.protocols import Protocol

    axis, level = perturbation.axis, float(perturbation.level)
    rng = _rng(seed, case_id, perturbation.key())
    camera_T_root = truth.camera_T_link[model.root_link]
    n = int(level) if axis == "points" else CLEAN_POINTS
    obs = _subsample(clean_hi, n, _rng(seed, case_id, f"subsample{n}"))
    if axis == "init_error":
        init = _init_pose(camera_T_root, level, diagonal, rng)
    else:
        init = Protocol("refine", 30.0, 0.05, seed).initial_root_pose(case_id, camera_T_root, diagonal)
    if not perturbation.is_clean:
        if axis == "depth_noise":
            noise = rng.normal(0.0, level * diagonal, size=len(obs.points))
            obs = replace(obs, points=obs.points * (1.0 + noise / obs.points[:, 2])[:, None])
        elif axis == "outliers":
            obs = _add_outliers(obs, level, diagonal, rng)
        elif axis == "boundary_flips":
            obs = _boundary_flips(model, obs, level, rng)
        elif axis == "random_flips":
            obs = _random_flips(obs, level, rng)
        elif axis == "occlusion":
            obs = _occlude(obs, level, rng)
        elif axis == "combined":
            obs = _add_outliers(_random_flips(obs, 0.1 * level, rng), 0.2 * level, diagonal, rng)
    return replace(obs, init_root_pose=init)
