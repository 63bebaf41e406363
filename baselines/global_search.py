"""Root-pose hypotheses from scratch: start rotations covering SO(3) (or, where the observation
says which way is up, the turns about that axis), each placed behind the observed root points and
refined by a few batched point-to-plane ICP steps on a few hundred of them (nearest points looked
up in a voxel grid), the distinct ones given a few exact steps and ranked by how well the root part
explains its points (camera_T_root, metres).

The rotations: the cube's 24, the icosahedron's 60 or those 60 twice, the second time turned
(every rotation lies within 62, 45 or about 35 degrees of one of them; ICP from there closes most
of the gap), or
``yaw_steps`` turns about ``up`` of the rotation that carries the model's up axis onto it, each
also tilted by ``tilt_deg`` towards ``tilts`` directions. An observation whose root is barely
seen registers the whole object (every joint at its prior state) to the whole cloud instead.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from artpose.geometry import NearestNeighbours, axis_angle_matrix, make_pose
from artpose.kinematics.samples import observed_by_part, part_samples, subsample
from artpose.kinematics.states import initial_states
from artpose.model import ArticulatedObject
from artpose.observation import Observation
from baselines.batched_icp import NearestGrid, point_to_plane_steps
from baselines.keypoint_starts import cube_rotations, distinct_best, placed_behind

__all__ = ["RootHypotheses", "root_hypotheses", "start_rotations", "up_rotations", "observed_up"]

DEFAULT_MODEL_UP = np.array([0.0, 0.0, 1.0])


@dataclass
class RootHypotheses:
    """Distinct camera_T_root poses (B, 4, 4), best first, with their root fit (B,): the mean
    Cauchy-truncated distance of the observed root points to the root model (metres, lower is
    better); ``starts``: how many start poses were refined."""

    poses: np.ndarray
    fits: np.ndarray
    starts: int

    def __repr__(self) -> str:
        return f"RootHypotheses({len(self.poses)} of {self.starts} starts, best fit {self.fits[:1]})"


def observed_up(observation: Observation) -> tuple[np.ndarray | None, np.ndarray]:
    """(up in the camera frame or None, the model's up axis in its root-link frame): unit vectors
    from the observation's ``up`` and ``model_up`` (+z when not given)."""
    up = getattr(observation, "up", None)
    model_up = getattr(observation, "model_up", None)
    model_up = _unit("model_up", DEFAULT_MODEL_UP if model_up is None else model_up)
    return (None if up is None else _unit("up", up)), model_up


def _unit(name: str, vector) -> np.ndarray:
    """``vector`` (3,) scaled to unit length; ObservationError unless it is a finite nonzero 3-vector."""
    from artpose.errors import ObservationError

    value = np.asarray(vector, dtype=float).reshape(-1)
    norm = float(np.linalg.norm(value)) if value.shape == (3,) else 0.0
    if not np.isfinite(norm) or norm < 1e-9:
        raise ObservationError(f"{name}: expected a finite nonzero (3,) direction, got {vector!r}")
    return value / norm


def start_rotations(group: str, seed: int = 0) -> np.ndarray:
    """camera_R_root starts (B, 3, 3) covering SO(3): "cube" (24), "icosahedral" (60) or
    "icosahedral-2" (120: the 60 as they are and turned by one rotation drawn from ``seed``)."""
    if group == "cube":
        return cube_rotations()
    icosahedral = Rotation.create_group("I").as_matrix()
    if group == "icosahedral":
        return icosahedral
    return np.concatenate([icosahedral, Rotation.random(random_state=seed).as_matrix() @ icosahedral])


def _aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation carrying unit vector ``a`` onto unit vector ``b``."""
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(np.dot(a, b))
    if sin < 1e-9:
        if cos > 0:
            return np.eye(3)
        other = np.eye(3)[int(np.argmin(np.abs(a)))]
        return axis_angle_matrix(np.cross(a, other) / np.linalg.norm(np.cross(a, other)), np.pi)
    return axis_angle_matrix(axis / sin, np.arctan2(sin, cos))


def up_rotations(up: np.ndarray, model_up: np.ndarray, yaw_steps: int, tilt_deg: float = 0.0,
                 tilts: int = 0) -> np.ndarray:
    """camera_R_root starts (B, 3, 3) that carry ``model_up`` (root frame) onto ``up`` (camera
    frame), turned about ``up`` by ``yaw_steps`` even steps; with ``tilts`` > 0 each also tilted by
    ``tilt_deg`` about ``tilts`` axes normal to ``up``."""
    align = _aligning(model_up, up)
    yaws = np.stack([axis_angle_matrix(up, a) @ align
                     for a in np.linspace(0.0, 2 * np.pi, yaw_steps, endpoint=False)])
    if tilts <= 0 or tilt_deg <= 0:
        return yaws
    side = np.cross(up, np.eye(3)[int(np.argmin(np.abs(up)))])
    side /= np.linalg.norm(side)
    turns = [axis_angle_matrix(axis_angle_matrix(up, a) @ side, np.radians(tilt_deg))
             for a in np.linspace(0.0, 2 * np.pi, tilts, endpoint=False)]
    return np.concatenate([yaws] + [t @ yaws for t in turns])


def _root_problem(model: ArticulatedObject, observation: Observation, points: int, min_root_points: int,
                  seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(observed points, model points, model normals) to register: the observed root points and
    the root part's samples, or, where the root is barely seen (or unlabelled), the whole cloud and
    the whole object at its prior joint states (model points in the root frame)."""
    samples = part_samples(model, 1500, seed)
    root = observed_by_part(model, observation)[0] if observation.labels is not None else np.zeros((0, 3))
    if len(root) >= min_root_points and samples.has_geometry(0):
        return subsample(root, points), samples.points[0], samples.normals[0]
    base_T_part = model.part_poses(initial_states(model, None))
    parts = [p for p in range(len(model.parts)) if samples.has_geometry(p)]
    model_points = np.concatenate([samples.points[p] @ base_T_part[p][:3, :3].T + base_T_part[p][:3, 3] for p in parts])
    normals = np.concatenate([samples.normals[p] @ base_T_part[p][:3, :3].T for p in parts])
    return subsample(observation.points, points), model_points, normals


_GRIDS: "weakref.WeakKeyDictionary[ArticulatedObject, dict]" = weakref.WeakKeyDictionary()


def _lookup(model: ArticulatedObject, model_points: np.ndarray, cells: int):
    """The nearest-point lookup of ``model_points``: a NearestGrid of ``cells`` voxels a side
    (cached per model object and point set), or an exact KD-tree when ``cells`` is 0."""
    if cells <= 0:
        return NearestNeighbours(model_points)
    per_model = _GRIDS.setdefault(model, {})
    key = (len(model_points), float(model_points[0, 0]), cells)
    if key not in per_model:
        per_model[key] = NearestGrid(model_points, 0.2 * model.diagonal, cells)
    return per_model[key]


def root_hypotheses(model: ArticulatedObject, observation: Observation, rotations: np.ndarray, *,
                    depths: tuple[float, ...] = (0.2, 0.5), points: int = 300, iterations: int = 8, robust_scale: float = 0.05, keep: int = 8,
                    min_root_points: int = 10, grid_cells: int = 32, exact_iterations: int = 3,
                    seed: int = 0) -> RootHypotheses:
    """The ``keep`` best distinct root poses from ``rotations`` (B, 3, 3), each placed behind the
    observed root points by each of ``depths`` (fractions of the model's depth along the viewing
    ray: a box seen face on or over an edge hides a different share of itself), refined by ``iterations`` Cauchy-weighted (``robust_scale`` of the
    diagonal) point-to-plane ICP steps on at most ``points`` of them."""
    observed, model_points, normals = _root_problem(model, observation, points, min_root_points, seed)
    tree = _lookup(model, model_points, grid_cells)
    centre = 0.5 * (model_points.min(0) + model_points.max(0))
    starts = np.concatenate([make_pose(rotations, placed_behind(rotations, observed.mean(0), model_points, centre, d))
                             for d in depths])
    sigma = robust_scale * model.diagonal
    poses = point_to_plane_steps(starts, observed, tree, normals, sigma, iterations)
    chosen = distinct_best(_fits(poses, observed, tree, sigma), poses, keep, model.diagonal)
    poses = poses[chosen]
    if exact_iterations and not isinstance(tree, NearestNeighbours):  # the survivors' last steps exact
        tree = NearestNeighbours(model_points)
        poses = point_to_plane_steps(poses, observed, tree, normals, sigma, exact_iterations)
    fits = _fits(poses, observed, tree, sigma)
    order = np.argsort(fits, kind="stable")
    return RootHypotheses(poses[order], fits[order], len(starts))


def _fits(poses: np.ndarray, observed: np.ndarray, tree, sigma: float) -> np.ndarray:
    """Mean Cauchy-truncated distance (B,), metres, of the observed points to the model at each pose."""
    dist = tree.query((observed[None] - poses[:, None, :3, 3]) @ poses[:, :3, :3])[0]
    return (dist / (1.0 + dist / sigma)).mean(axis=1)
