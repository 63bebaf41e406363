"""Per-case error metrics of one estimate against ground truth.

The lifecycle follows evo's metrics: first the data of a model is processed once
(:class:`ModelReference`: part centres and ADD points in each part frame), then one estimate is
scored against ground truth (:func:`score_estimate` -> :class:`CaseMetrics`), and statistics over
many cases live in :mod:`evaluation.stats`. Every field carries its unit in its name.

- ``rot_err_deg``: geodesic angle between the estimated and true rotation of the part frame.
- ``trans_err_m``: distance between the estimated and true position of the part's centre (the
  area-weighted surface centroid of the part mesh), ``trans_err_frac`` the same over the object's
  bounding-box diagonal.
- ``add_m``: ADD, the mean distance between the part's model points posed by the estimate and by
  the truth.
- ``rot_err_sym_deg``: the symmetry-aware rotation error, the smallest rotation error against the
  truth turned by any of the part's self-symmetries (:mod:`evaluation.symmetry`; rotations about
  the part's centre, so the translation error needs no symmetric twin); ``add_s_m``: ADD-S, the mean
  distance from each model point posed by the estimate to the nearest one posed by the truth.
- ``joint_err_deg`` (revolute / continuous, wrapped to [0, 180]) or ``joint_err_m`` (prismatic).
- ``success_<a>deg_<b>cm``: rotation error <= a degrees and translation error <= b centimetres;
  ``success_<a>deg_<b>pct`` the same with b % of the object diagonal, and
  ``success_sym_<a>deg_<b>pct`` with the symmetry-aware rotation error.
- ``point_accuracy`` (observations whose labels were withheld): share of the observed points, over
  the points of parts with at least ``POINT_ACCURACY_MIN_POINTS`` labelled points, that the method
  assigned to their labelled part (an outlier the method assigned to none counts as wrong: the
  labels give every point a part).

Parts without geometry (helper links) are skipped in part metrics; their joints still count.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from artpose.errors import ArtposeError
from artpose.geometry import is_rigid, rotation_error_deg, transform_points, wrap_angle
from artpose.model import ArticulatedObject
from artpose.observation import GroundTruth, Observation
from artpose.pipeline import RIGID_TOL

from evaluation.symmetry import add_s, part_symmetries, symmetric_rotation_error_deg

__all__ = ["SUCCESS_THRESHOLDS", "RELATIVE_SUCCESS_THRESHOLDS", "success_key", "relative_success_key",
           "symmetric_success_key", "ModelReference", "PartError", "JointError", "CaseMetrics",
           "MetricsError", "score_estimate", "scored_parts", "wrap_angle", "point_accuracy",
           "POINT_ACCURACY_MIN_POINTS"]

#: (degrees, metres) pairs; the first is the headline 5 degrees / 5 cm.
SUCCESS_THRESHOLDS: tuple[tuple[float, float], ...] = ((5.0, 0.05), (2.0, 0.02), (1.0, 0.01))
#: (degrees, fraction of the object diagonal) pairs: 5 cm is a tenth of a scissors' size and a
#: twentieth of a dishwasher's, so "5 deg / 5 % of the diagonal" compares categories of other sizes
RELATIVE_SUCCESS_THRESHOLDS: tuple[tuple[float, float], ...] = ((5.0, 0.05),)
ADD_POINTS_PER_PART = 256
#: parts seen by fewer labelled points are left out of ``point_accuracy``
POINT_ACCURACY_MIN_POINTS = 100


class MetricsError(ArtposeError):
    """An estimate or ground truth that cannot be scored (a missing link or joint)."""


def success_key(max_rot_deg: float, max_trans_m: float) -> str:
    return f"success_{max_rot_deg:g}deg_{max_trans_m * 100:g}cm"


def relative_success_key(max_rot_deg: float, max_trans_frac: float) -> str:
    return f"success_{max_rot_deg:g}deg_{max_trans_frac * 100:g}pct"


def symmetric_success_key(max_rot_deg: float, max_trans_frac: float) -> str:
    """The key of :func:`relative_success_key`'s threshold scored with the symmetry-aware rotation error."""
    return f"success_sym_{max_rot_deg:g}deg_{max_trans_frac * 100:g}pct"


def scored_parts(model: ArticulatedObject) -> list:
    """The parts that part metrics score: those with geometry (helper links are skipped)."""
    return [p for p in model.parts if not p.mesh.is_empty and p.mesh.triangle_areas.sum() > 0]


class ModelReference:
    """What scoring needs of one model, computed once: per part its centre, ADD points and
    self-symmetries (part frame; :func:`evaluation.symmetry.part_symmetries`), the object
    diagonal, and which observation links belong to which part."""

    def __init__(self, model: ArticulatedObject, add_points: int = ADD_POINTS_PER_PART, seed: int = 0):
        self.model = model
        self.diagonal_m = float(model.diagonal)
        self.parts = scored_parts(model)
        self.centre = {p.index: _surface_centroid(p.mesh.vertices, p.mesh.faces) for p in self.parts}
        samples = model.sample_part_points(add_points, seed=seed)
        self.add_points = {p.index: samples[p.index] for p in self.parts}
        self.symmetries = {p.index: part_symmetries(p.mesh, self.centre[p.index], self.add_points[p.index])
                           for p in self.parts}

    def __repr__(self) -> str:
        return f"ModelReference({self.model.name!r}, parts={[p.index for p in self.parts]}, diagonal_m={self.diagonal_m:.3f})"


def _surface_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return (areas[:, None] * tri.mean(axis=1)).sum(0) / areas.sum()


@dataclass
class PartError:
    """Errors of one part (``index`` into model.parts, root = 0); ``n_obs`` observed points;
    ``rot_err_sym_deg`` and ``add_s_m`` the symmetry-aware rotation error and ADD-S."""

    index: int
    frame_link: str
    n_obs: int
    rot_err_deg: float
    trans_err_m: float
    trans_err_frac: float
    add_m: float
    success: dict[str, bool] = field(default_factory=dict)
    rot_err_sym_deg: float | None = None
    add_s_m: float | None = None


@dataclass
class JointError:
    """State error of one movable joint: degrees for revolute/continuous, metres for prismatic."""

    index: int
    name: str
    type: str
    part: int
    joint_err_deg: float | None = None
    joint_err_m: float | None = None

    @property
    def value(self) -> float:
        return self.joint_err_deg if self.joint_err_deg is not None else float(self.joint_err_m)


@dataclass
class CaseMetrics:
    """All errors of one case; ``success`` holds for the case when every scored part succeeds."""

    parts: list[PartError]
    joints: list[JointError]
    success: dict[str, bool]

    def to_json(self) -> dict[str, Any]:
        return {
            "parts": [asdict(p) for p in self.parts],
            "joints": [{k: v for k, v in asdict(j).items() if v is not None} for j in self.joints],
            "success": dict(self.success),
        }


def _true_camera_T_link(model: ArticulatedObject, truth: GroundTruth) -> dict[str, np.ndarray]:
    """Ground-truth poses of every link; links the file leaves out follow from the root and joints."""
    if all(n in truth.camera_T_link for n in model.link_names):
        return truth.camera_T_link
    if model.root_link not in truth.camera_T_link:
        raise MetricsError(f"ground truth: expected camera_T_link of the root link {model.root_link!r}")
    missing = set(model.joint_names) - set(truth.joints)
    if missing:
        raise MetricsError(f"ground truth: expected states of joints {sorted(missing)}")
    camera_T_root = truth.camera_T_link[model.root_link]
    base_T = model.forward_kinematics({k: truth.joints[k] for k in model.joint_names})
    return {n: truth.camera_T_link.get(n, camera_T_root @ base_T[n]) for n in model.link_names}


def _observed_counts(model: ArticulatedObject, observation: Observation | None) -> dict[int, int]:
    counts = {p.index: 0 for p in model.parts}
    if observation is None or observation.labels is None:
        return counts
    per_label = np.bincount(observation.labels, minlength=len(observation.link_names))
    for name, count in zip(observation.link_names, per_label):
        if name in model.part_of_link:
            counts[model.part_of_link[name]] += int(count)
    return counts


def score_estimate(reference: ModelReference, camera_T_link: Mapping[str, np.ndarray],
                   joints: Mapping[str, float], truth: GroundTruth, observation: Observation | None = None,
                   thresholds: Sequence[tuple[float, float]] = SUCCESS_THRESHOLDS) -> CaseMetrics:
    """Score an estimate (``camera_T_link`` of the part frame links, ``joints`` by name) against
    ``truth``. Raises MetricsError when the estimate lacks a part's frame link or a joint, when a
    pose is not a rigid transform or a joint state is not finite (the evaluator records the case
    as failed)."""
    model = reference.model
    true_T = _true_camera_T_link(model, truth)
    counts = _observed_counts(model, observation)
    parts: list[PartError] = []
    for part in reference.parts:
        if part.frame_link not in camera_T_link:
            raise MetricsError(f"estimate: expected camera_T_link of link {part.frame_link!r} (part {part.index})")
        est = np.asarray(camera_T_link[part.frame_link], dtype=float)
        gt = np.asarray(true_T[part.frame_link], dtype=float)
        if est.shape != (4, 4) or not np.all(np.isfinite(est)):
            raise MetricsError(f"estimate: camera_T_link[{part.frame_link!r}] must be a finite 4x4 matrix")
        if not is_rigid(est, tol=RIGID_TOL):
            raise MetricsError(f"estimate: camera_T_link[{part.frame_link!r}] must be a rigid transform "
                               "(orthonormal rotation with det +1, last row 0 0 0 1)")
        centre = reference.centre[part.index][None]
        trans = float(np.linalg.norm(transform_points(est, centre) - transform_points(gt, centre)))
        pts = reference.add_points[part.index]
        est_pts, gt_pts = transform_points(est, pts), transform_points(gt, pts)
        add = float(np.linalg.norm(est_pts - gt_pts, axis=1).mean())
        rot = float(rotation_error_deg(est, gt))
        rot_sym = symmetric_rotation_error_deg(est, gt, reference.symmetries[part.index])
        ok = {success_key(a, t): bool(rot <= a and trans <= t) for a, t in thresholds}
        for a, f in RELATIVE_SUCCESS_THRESHOLDS:
            ok[relative_success_key(a, f)] = bool(rot <= a and trans <= f * reference.diagonal_m)
            ok[symmetric_success_key(a, f)] = bool(rot_sym <= a and trans <= f * reference.diagonal_m)
        parts.append(PartError(part.index, part.frame_link, counts[part.index], rot, trans,
                               trans / reference.diagonal_m, add, ok, rot_sym, add_s(est_pts, gt_pts)))
    joint_errors: list[JointError] = []
    for index, joint in enumerate(model.movable_joints):
        if joint.name not in joints:
            raise MetricsError(f"estimate: expected the state of joint {joint.name!r}")
        if joint.name not in truth.joints:
            raise MetricsError(f"ground truth: expected the state of joint {joint.name!r}")
        try:
            value = float(joints[joint.name])
        except (TypeError, ValueError):
            raise MetricsError(f"estimate: expected a number as the state of joint {joint.name!r}, "
                               f"got {joints[joint.name]!r}") from None
        if not np.isfinite(value):
            raise MetricsError(f"estimate: expected a finite state of joint {joint.name!r}, got {value}")
        delta = value - float(truth.joints[joint.name])
        err = JointError(index, joint.name, joint.type.value, model.part_of_link[joint.child])
        if joint.is_angular:
            err.joint_err_deg = float(np.degrees(abs(wrap_angle(delta))))
        else:
            err.joint_err_m = abs(delta)
        joint_errors.append(err)
    keys = [success_key(a, t) for a, t in thresholds] + [key(a, f) for a, f in RELATIVE_SUCCESS_THRESHOLDS
                                                         for key in (relative_success_key, symmetric_success_key)]
    success = {k: all(p.success[k] for p in parts) for k in keys}
    return CaseMetrics(parts, joint_errors, success)


def point_accuracy(model: ArticulatedObject, observation: Observation, point_links: Sequence[str | None],
                   min_points: int = POINT_ACCURACY_MIN_POINTS) -> float | None:
    """Share of the points of ``observation`` (labelled: the truth) whose assigned link in
    ``point_links`` (one per point, input order; None for an outlier) belongs to their labelled
    part, over the points of parts with at least ``min_points`` labelled points; None when no part
    has that many. Raises MetricsError when ``point_links`` does not hold one entry per point."""
    if len(point_links) != len(observation.points):
        raise MetricsError(f"estimate: expected point_links for each of the {len(observation.points)} observed "
                           f"points, got {len(point_links)}")
    part_of_label = np.array([model.part_of_link.get(n, -1) for n in observation.link_names], dtype=np.int64)
    truth = part_of_label[observation.labels]
    assigned = np.array([model.part_of_link.get(n, -1) if n is not None else -1 for n in point_links],
                        dtype=np.int64)
    parts, counts = np.unique(truth[truth >= 0], return_counts=True)
    scored = np.isin(truth, parts[counts >= min_points])
    if not scored.any():
        return None
    return float(np.mean(assigned[scored] == truth[scored]))
