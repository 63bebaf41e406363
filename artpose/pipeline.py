"""From a model and an observation to per-part poses: ``estimate(...)`` and the Estimate result.

A method (see :mod:`artpose.registry`) is any object with
``estimate(model, observation) -> Estimate``; the usual one is an Estimator made of a root
:class:`~artpose.registration.Registrar` and a child solver (:mod:`artpose.kinematics`).
"""
from __future__ import annotations

import json
import logging
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from artpose.model import ArticulatedObject
from artpose.observation import Observation, atomic_write_text
from artpose.registration import register_with_normals

__all__ = ["Estimate", "Method", "MethodRun", "Estimator", "estimate", "estimate_files", "downsample_large",
           "prepare_method",
           "MAX_OBSERVED_POINTS"]

log = logging.getLogger(__name__)

#: observations with more points are voxel-downsampled (per label) before a method sees them
MAX_OBSERVED_POINTS = 200_000
#: tolerance of the rigidity checks on a method's poses (the evaluator's as well)
RIGID_TOL = 1e-4


def downsample_large(observation: Observation, max_points: int | None = MAX_OBSERVED_POINTS) -> Observation:
    """``observation`` itself when it holds at most ``max_points`` points; otherwise a copy
    voxel-downsampled per label (one centroid per occupied (voxel, label) cell, so part labels
    stay apart; an unlabelled cloud one centroid per occupied voxel) to at most ``max_points`` points, with a logged warning. The voxel edge is found
    by a few rescalings from the cloud's extent; deterministic (no randomness)."""
    n = len(observation.points)
    if max_points is None or n <= max_points:
        return observation
    from artpose.errors import ConfigError

    if max_points < 1:
        raise ConfigError(f"max_points: expected at least 1, got {max_points}")
    points = observation.points
    labelled = observation.labels is not None
    labels = observation.labels if labelled else np.zeros(n, dtype=np.int64)
    n_labels = len(observation.link_names) if labelled else 1
    lo = points.min(0)
    extent = float(np.linalg.norm(points.max(0) - lo)) or 1.0
    voxel = extent / np.sqrt(max_points)  # a surface of this extent holds about max_points such cells
    for _ in range(12):
        cells = np.floor((points - lo) / voxel).astype(np.int64)  # at most sqrt(max_points) + 1 per axis
        dims = cells.max(0) + 1
        keys = ((cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]) * n_labels + labels
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        if len(counts) <= max_points:
            break
        voxel *= max(np.sqrt(len(counts) / max_points), 1.05)
    inverse = inverse.ravel()
    m = len(counts)
    centroids = np.stack([np.bincount(inverse, points[:, k], minlength=m) for k in range(3)], 1) / counts[:, None]
    cell_labels = np.zeros(m, dtype=np.int64)
    cell_labels[inverse] = labels
    log.warning("observation of %d points: voxel-downsampled per label to %d points (voxel %.4g m) "
                "to bound memory (limit %d)", n, m, voxel, max_points)
    if not labelled:
        return replace(observation, points=centroids)
    return replace(observation, points=centroids, labels=cell_labels, link_names=list(observation.link_names))


def _json_hypothesis(hypothesis: Mapping[str, Any]) -> dict[str, Any]:
    """A hypothesis as plain JSON values (arrays as nested lists, numpy scalars as floats)."""
    def plain(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, (np.floating, np.integer, np.bool_)):
            return value.item()
        return value

    return {str(k): plain(v) for k, v in hypothesis.items()}


@dataclass
class Estimate:
    """Per-link poses and joint states of one observation.

    camera_T_link: 4x4 pose of every URDF link frame in the camera frame (metres).
    joints: state of every movable joint (radians for revolute/continuous, metres for prismatic).
    time_s: seconds spent estimating (model loading and imports excluded).
    unobserved_parts: frame links of parts that had no observed points (their state comes from priors).
    point_links: where the observation had no labels, for every observed point (input order) the
        frame link of the part it was assigned to, or None for an outlier; None otherwise.
    hypotheses: from a method that searched for the root pose, the distinct root poses it
        weighed, best first: dicts with ``camera_T_root`` (4x4 nested list, metres) and ``cost``
        (lower is better, comparable within one estimate), and what else the method knows of
        each; None from other methods.
    ambiguous: from such a method, whether the runner-up hypothesis explains the observation as
        well as the best within the noise (a body symmetric where it is seen); None otherwise.
    """

    method: str
    camera_T_link: dict[str, np.ndarray]
    joints: dict[str, float]
    time_s: float = 0.0
    unobserved_parts: list[str] = field(default_factory=list)
    extras: dict[str, Any] = field(default_factory=dict)
    point_links: list[str | None] | None = None
    hypotheses: list[dict[str, Any]] | None = None
    ambiguous: bool | None = None

    def to_json(self) -> dict[str, Any]:
        """The estimate contract's OUT.json (plus ``unobserved_parts``; ``point_links`` only
        where the method labelled the points itself; ``hypotheses`` and ``ambiguous`` only from
        a method that searched)."""
        out = {
            "method": self.method,
            "camera_T_link": {k: np.asarray(v, dtype=float).tolist() for k, v in self.camera_T_link.items()},
            "joints": {k: float(v) for k, v in self.joints.items()},
            "time_s": float(self.time_s),
            "unobserved_parts": list(self.unobserved_parts),
        }
        if self.point_links is not None:
            out["point_links"] = list(self.point_links)
        if self.hypotheses is not None:
            out["hypotheses"] = [_json_hypothesis(h) for h in self.hypotheses]
        if self.ambiguous is not None:
            out["ambiguous"] = bool(self.ambiguous)
        return out

    @staticmethod
    def from_json(data: dict[str, Any]) -> "Estimate":
        return Estimate(
            data["method"],
            {k: np.asarray(v, dtype=float) for k, v in data["camera_T_link"].items()},
            {k: float(v) for k, v in data["joints"].items()},
            float(data.get("time_s", 0.0)),
            list(data.get("unobserved_parts", [])),
            point_links=list(data["point_links"]) if data.get("point_links") is not None else None,
            hypotheses=[dict(h) for h in data["hypotheses"]] if data.get("hypotheses") is not None else None,
            ambiguous=bool(data["ambiguous"]) if data.get("ambiguous") is not None else None,
        )

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, json.dumps(self.to_json(), indent=1))

    def check_contract(self, model: ArticulatedObject) -> "Estimate":
        """Raise EstimateError unless this is what the estimate contract promises for ``model``: a
        finite rigid camera_T_link for every link and a finite state for every movable joint, no
        other names. ``estimate`` and ``estimate_files`` check every result before handing it on."""
        from artpose.errors import EstimateError
        from artpose.geometry import is_rigid

        name = self.method or "the method"
        for what, given, expected in (("camera_T_link", self.camera_T_link, model.link_names),
                                      ("joints", self.joints, model.joint_names)):
            missing = [k for k in expected if k not in given]
            unknown = [k for k in given if k not in expected]
            if missing or unknown:
                raise EstimateError(f"{name}: expected {what} for exactly the model's {len(expected)} names; "
                                    f"missing {missing[:5]}, unknown {unknown[:5]}")
        for link, pose in self.camera_T_link.items():
            try:
                pose = np.asarray(pose, dtype=float)
            except (TypeError, ValueError):  # text, None, ragged lists
                pose = None
            if pose is None or not is_rigid(pose, tol=RIGID_TOL):
                raise EstimateError(f"{name}: expected camera_T_link[{link!r}] to be a finite rigid 4x4 transform "
                                    "(orthonormal rotation, det +1, last row 0 0 0 1)")
        for joint, value in self.joints.items():
            if not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(value):
                raise EstimateError(f"{name}: expected a finite number as the state of joint {joint!r}, got {value!r}")
        return self

    def __repr__(self) -> str:
        return f"Estimate({self.method!r}, links={len(self.camera_T_link)}, joints={self.joints}, time_s={self.time_s:.4f})"


class Method(Protocol):
    name: str

    def estimate(self, model: ArticulatedObject, observation: Observation) -> Estimate: ...


def _as_model(model: ArticulatedObject | str | Path) -> ArticulatedObject:
    if isinstance(model, ArticulatedObject):
        return model
    from artpose.urdf import load_model

    return load_model(model)


def _as_observation(points: Any, model: ArticulatedObject, labels: Any = None, init: Any = None,
                    **inputs: Any) -> Observation:
    """The Observation of ``points`` in any input form (:func:`artpose.inputs.as_observation`):
    an Observation, a path, an (N, 3) array or an Open3D point cloud; ``labels`` index the model's
    link names; ``inputs`` are ``up`` and ``model_up`` and the depth image's ``intrinsics``, ``mask``
    and ``depth_scale``."""
    from artpose.inputs import as_observation

    return as_observation(points, model.link_names, labels=labels, init=init, **inputs)


def _checked_observation(observation: Observation, model: ArticulatedObject,
                         max_points: int | None) -> Observation:
    """``observation`` downsampled to at most ``max_points`` points (:func:`downsample_large`) and
    checked against ``model``'s link names."""
    observation = downsample_large(observation, max_points)
    observation.check_against(model.link_names)
    return observation


def prepare_method(method: Any, observation: Observation) -> None:
    """Let ``method`` build what it needs for ``observation`` (its ``prepare``, where it has one),
    so that the building stays out of the estimate's time."""
    prepare = getattr(method, "prepare", None)
    if prepare is not None:
        prepare(observation)


@dataclass
class MethodRun:
    """One method bound to one model: estimates one observation at a time, times the method's
    ``estimate`` alone (``time_s``, seconds), names the result after ``name`` (the registered
    name the method was built from; None keeps the method's own) and checks the result against
    the estimate contract."""

    model: ArticulatedObject
    method: Method
    name: str | None = None

    @property
    def needs_init(self) -> bool:
        """Whether the method refines an initial root pose (cannot run in global mode)."""
        return bool(getattr(self.method, "needs_init", False))

    def __call__(self, observation: Observation) -> Estimate:
        prepare_method(self.method, observation)
        start = time.perf_counter()
        result = self.method.estimate(self.model, observation)
        result.time_s = time.perf_counter() - start
        if self.name is not None:
            result.method = self.name
        return result.check_contract(self.model)


def estimate(model: ArticulatedObject | str | Path, points: Any, labels: Any = None, init: Any = None,
             up: Any = None, model_up: Any = None, method: str | Method = "auto",
             overrides: Mapping[str, Any] | None = None, *, intrinsics: Any = None, mask: Any = None,
             depth_scale: float | None = None, **options: Any) -> Estimate:
    """Estimate every link's camera_T_link and every joint state of ``model`` seen in ``points``.

    ``points`` is an Observation, a path (an observation .npz, a point cloud file, a depth image
    with ``intrinsics``, an optional ``mask`` and ``depth_scale``), an (N, 3) array (camera frame,
    metres) or an Open3D point cloud (legacy or tensor); see :mod:`artpose.inputs`. ``labels``
    (per-point link indices into ``model.link_names``, an array or a file) and ``init`` (a 4x4
    guess of camera_T_<root link>, an array or a file) replace the observation's own, as do ``up``
    (the direction against gravity in the camera frame) and ``model_up`` (the model's up axis in its
    root-link frame, default +z): three numbers each, or a string ``"X,Y,Z"``; methods without a
    gravity-aware mode ignore them.

    ``method`` is a registered name (``artpose methods`` lists them; the default ``auto`` refines
    an ``init_root_pose`` with reaper-fast and searches with search+reaper-fast without one) or a method
    object. ``overrides`` change the named method's configuration by dotted key
    (``{"registrar.polish": 5}``), as keyword ``options`` do by bare key. Without an
    initial root pose the method must work in global mode or raise ArtposeError.
    """
    from artpose.registry import get_method

    model = _as_model(model)
    max_observed = options.pop("max_observed_points", MAX_OBSERVED_POINTS)
    observation = _as_observation(points, model, labels, init, up=up, model_up=model_up, intrinsics=intrinsics,
                                  mask=mask, depth_scale=depth_scale)
    observation = _checked_observation(observation, model, max_observed)
    if isinstance(method, str):
        return MethodRun(model, get_method(method, **options, **dict(overrides or {})), method)(observation)
    return MethodRun(model, method)(observation)


def _no_init_error(name: str, where: str = "") -> Exception:
    from artpose.errors import RegistrationError
    from artpose.registry import list_methods

    global_names = [s.name for s in list_methods() if s.global_mode]
    return RegistrationError(
        f"{where}method {name!r} refines an initial root pose: expected an observation with init_root_pose, "
        f"found none; give one, or use a global method ({', '.join(global_names) or 'none registered'})")


# ---------------------------------------------------------------- Estimator (root registrar + child solver)
class Estimator:
    """A root :class:`~artpose.registration.Registrar` followed by a child solver
    (:class:`~artpose.kinematics.ChildSolver`).

    The root part's model samples (``root_points`` of them, cached per model object) are registered
    to the observed root points (at most ``max_root_target``, evenly strided), starting from
    ``observation.init_root_pose``. A local registrar
    without an init raises an ArtposeError naming the global methods. When the root is seen by
    fewer than ``min_root_points`` points (a laptop seen from its screen side), the registrar is
    skipped: the init (or, in global mode, a registration of the whole object) is handed on and the
    joint solve fixes the root from the children. The child solver then gives the root pose (refined
    or kept) and every joint state.

    Points without labels are assigned to parts by :mod:`artpose.point_assignment` first, starting
    from the init or the whole object registered to the whole cloud: ``assignment_rounds``
    assignments (each followed by the root registration and the joint solve) keep the points
    within ``assignment_start`` of the diagonal (the rounds stop once an assignment changes fewer
    than ``assignment_settled`` of the points); of the solutions the one the cloud fits best is
    kept, and its assignment within ``assignment_outlier`` of the diagonal (the rest outliers)
    is the estimate's ``point_links``. Distances go to ``assignment_samples`` surface samples per
    part with ``assignment_slack`` of the diagonal along their tangent planes
    (:func:`~artpose.point_assignment.surface_distance`); a part given fewer than
    ``assignment_min_points`` points gets none; the whole object is registered to at most
    ``assignment_start_target`` points of the cloud.
    """

    def __init__(self, root_registrar: Any, child_solver: Any, name: str = "", root_points: int = 1024,
                 min_root_points: int = 10, max_root_target: int = 800, seed: int = 0,
                 assignment_rounds: int = 2, assignment_start: float = 0.1, assignment_outlier: float = 0.03,
                 assignment_samples: int = 6000, assignment_slack: float = 0.01, assignment_min_points: int = 10,
                 assignment_start_target: int = 800, assignment_settled: float = 0.05):
        self.root_registrar = root_registrar
        self.child_solver = child_solver
        self.name = name or f"{getattr(root_registrar, 'name', 'root')}+{getattr(child_solver, 'name', 'children')}"
        from artpose.options import check_number

        check_number("root_points", root_points, integer=True, low=16)
        check_number("min_root_points", min_root_points, integer=True, low=0)
        check_number("max_root_target", max_root_target, integer=True, low=3)
        check_number("seed", seed, integer=True, low=0)
        check_number("assignment_rounds", assignment_rounds, integer=True, low=1)
        check_number("assignment_start", assignment_start, low=0)
        check_number("assignment_outlier", assignment_outlier, low=0)
        check_number("assignment_samples", assignment_samples, integer=True, low=16)
        check_number("assignment_slack", assignment_slack, low=0)
        self.assignment_samples = int(assignment_samples)
        self.assignment_slack = float(assignment_slack)
        check_number("assignment_min_points", assignment_min_points, integer=True, low=0)
        self.assignment_min_points = int(assignment_min_points)
        check_number("assignment_start_target", assignment_start_target, integer=True, low=3)
        self.assignment_start_target = int(assignment_start_target)
        check_number("assignment_settled", assignment_settled, low=0)
        self.assignment_settled = float(assignment_settled)
        self.assignment_rounds = int(assignment_rounds)
        self.assignment_start = float(assignment_start)
        self.assignment_outlier = float(assignment_outlier)
        self.root_points = int(root_points)
        self.min_root_points = min_root_points
        self.max_root_target = max_root_target
        self.seed = seed
        self._sources: "weakref.WeakKeyDictionary[ArticulatedObject, tuple]" = weakref.WeakKeyDictionary()

    def __getstate__(self) -> dict[str, Any]:  # picklable for process pools; the cache is rebuilt
        state = dict(self.__dict__)
        state["_sources"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._sources = weakref.WeakKeyDictionary()

    @property
    def needs_init(self) -> bool:
        """Whether an observation must carry ``init_root_pose`` (the root registrar is local)."""
        return bool(getattr(self.root_registrar, "needs_init", True))

    def _source(self, model: ArticulatedObject) -> tuple[np.ndarray, np.ndarray]:
        """Root-part surface samples in the root frame and their triangles' unit normals (seeded,
        cached on the model object)."""
        if model not in self._sources:
            rng = np.random.default_rng(self.seed)
            self._sources[model] = model.root_part.mesh.sample_with_normals(self.root_points, rng)
        return self._sources[model]

    def _whole_source(self, model: ArticulatedObject) -> np.ndarray:
        from artpose.kinematics.states import initial_states

        return model.sample_surface(self.root_points, self.seed, initial_states(model, None))[0]

    def _root_pose(self, model: ArticulatedObject, observation: Observation) -> tuple[np.ndarray, dict[str, Any]]:
        from artpose.errors import RegistrationError
        from artpose.geometry import is_rigid
        from artpose.kinematics.samples import observed_by_part

        init = observation.init_root_pose
        if init is None and self.needs_init:
            raise _no_init_error(self.name)
        root_observed = observed_by_part(model, observation)[0]
        source, normals = self._source(model)
        info: dict[str, Any] = {"root_observed_points": int(len(root_observed))}
        if len(root_observed) < self.min_root_points or len(source) == 0:
            if init is not None:
                info["root"] = "kept the init: too few root points to register"
                return init, info
            # global mode with an unseen root: place the whole object, the joint solve does the rest
            source, normals, target = self._whole_source(model), None, observation.points
            info["root"] = "registered the whole object: too few root points"
        else:
            from artpose.kinematics.samples import subsample

            target = subsample(root_observed, self.max_root_target)  # the joint solve refines the root anyway
        try:
            result = register_with_normals(self.root_registrar, source, target, init, normals)
        except RegistrationError as exc:
            if init is None:
                raise
            log.warning("%s: root registration failed (%s); keeping the init", self.name, exc)
            info["root"] = f"kept the init: {exc}"
            return init, info
        root_T = np.asarray(result.target_T_source)
        if root_T.dtype.kind not in "fiu" or not is_rigid(root_T.astype(float), tol=RIGID_TOL):
            raise RegistrationError(f"{self.name}: the root registrar {getattr(self.root_registrar, 'name', '')!r} "
                                    "returned a pose that is not a finite rigid 4x4 transform (a defect of the "
                                    "registrar, not of the input)")
        info.update(root_converged=bool(result.converged), root_iterations=int(result.iterations),
                    root_chamfer_m=float(result.chamfer_m), root_time_s=float(result.time_s),
                    root_message=result.message)
        return result.target_T_source, info

    def estimate(self, model: ArticulatedObject, observation: Observation, *,
                 q_init: np.ndarray | None = None) -> Estimate:
        """Every link's pose and every joint state of ``model`` seen in ``observation``. ``q_init``
        ((J,) joint states in ``model.joint_names`` order, radians or metres), when given, starts
        the child solver there instead of at scanned states (a tracker's previous frame); None
        leaves the estimate as it is without it."""
        start = time.perf_counter()
        observation.check_against(model.link_names)
        if observation.labels is None:
            return self._estimate_unlabelled(model, observation, start, q_init)
        # 1. the root part: registrar from the init (or globally)
        camera_T_root, info = self._root_pose(model, observation)
        # 2. the children (and the root refined) through the kinematics
        solution = self.child_solver.solve(model, observation, camera_T_root, q_init)
        return self._estimate_of(model, solution, info, start)

    def _estimate_of(self, model: ArticulatedObject, solution: Any, info: dict[str, Any], start: float) -> Estimate:
        """Every link's pose from the solved root pose and joint states."""
        base_T_link = model.forward_kinematics(solution.q)
        camera_T_link = {name: solution.camera_T_root @ base_T_link[name] for name in model.link_names}
        info["kinematics"] = solution.extras
        info["kinematics_cost_m"] = float(solution.cost)
        return Estimate(self.name, camera_T_link, model.joint_dict(solution.q), time.perf_counter() - start,
                        list(solution.unobserved_parts), info)

    def _estimate_unlabelled(self, model: ArticulatedObject, observation: Observation, start: float,
                             q_init: np.ndarray | None = None) -> Estimate:
        """Points without labels: from the start (the init or the whole object, every joint at its
        prior state, registered to the whole cloud from the init or globally, whichever the cloud
        fits better), ``assignment_rounds`` times: assign every point within ``assignment_start``
        of the diagonal to its nearest part surface at the current estimate, register the root to
        the points assigned to it and solve the joints, stopping once the assignment at a solution
        changes fewer than ``assignment_settled`` of the points. Of the solutions the one the cloud fits
        best (mean distance to the surface, cut at ``assignment_outlier`` of the diagonal) is
        kept; its assignment, points beyond ``assignment_outlier`` made outliers, gives
        ``point_links``. ``q_init`` replaces the prior states of the start and starts every
        joint solve there."""
        from artpose.kinematics.samples import part_samples
        from artpose.kinematics.states import initial_states
        from artpose.kinematics.tree import KinematicTree
        from artpose.point_assignment import assign_points, assigned_observation

        tree = KinematicTree(model)
        samples = part_samples(model, self.assignment_samples, self.seed)
        diagonal = model.diagonal
        cut = self.assignment_outlier * diagonal

        def assign(camera_T_root, q):
            return assign_points(observation.points, samples, tree.poses(camera_T_root, q)[0],
                                 self.assignment_start * diagonal, self.assignment_slack * diagonal,
                                 self.assignment_min_points)

        def fit(assignment) -> float:
            return float(np.minimum(assignment.distance, cut).mean())

        # the start: the init or the whole object registered from it, whichever the cloud fits better
        q = initial_states(model, q_init)
        starts = [pose for pose in (observation.init_root_pose, self._whole_object_pose(model, observation))
                  if pose is not None]
        fits = [assign(pose, q) for pose in starts]
        chosen = int(np.argmin([fit(a) for a in fits]))
        camera_T_root, assignment, best, info = starts[chosen], fits[chosen], None, {}
        info["assignment_start"] = "init" if observation.init_root_pose is not None and chosen == 0 else "whole object"
        for round_ in range(self.assignment_rounds):
            # the root registered from the current estimate; the first joint solve also weighs the init
            camera_T_root, root_info = self._root_pose(
                model, assigned_observation(model, observation, assignment, camera_T_root))
            seen = assigned_observation(model, observation, assignment,
                                        camera_T_root if round_ else observation.init_root_pose)
            solution = self.child_solver.solve(model, seen, camera_T_root, q_init)
            previous = assignment
            camera_T_root, assignment = solution.camera_T_root, assign(solution.camera_T_root, solution.q)
            if best is None or fit(assignment) < best[0]:
                best = (fit(assignment), solution, assignment, dict(root_info, assignment_round=round_ + 1))
            if assignment.changed(previous) < self.assignment_settled:
                break
        _, solution, assignment, root_info = best
        assignment = assignment.within(cut)
        info.update(root_info, assignment_outliers=int((~assignment.inliers).sum()))
        result = self._estimate_of(model, solution, info, start)
        result.point_links = assignment.point_links(model)
        return result

    def _whole_object_pose(self, model: ArticulatedObject, observation: Observation) -> np.ndarray:
        """camera_T_root of the whole object (every joint at its prior state) registered to the
        whole cloud, from ``init_root_pose`` (kept where the registration fails) or globally."""
        from artpose.errors import RegistrationError
        from artpose.kinematics.samples import subsample

        target = subsample(observation.points, self.assignment_start_target)
        init = observation.init_root_pose
        try:
            result = register_with_normals(self.root_registrar, self._whole_source(model), target, init, None)
        except RegistrationError as exc:
            if init is None:
                raise
            log.warning("%s: whole-object registration failed (%s); starting from the init", self.name, exc)
            return init
        return np.asarray(result.target_T_source, dtype=float)

    def __repr__(self) -> str:
        return f"Estimator({self.name!r}, {self.root_registrar!r}, {self.child_solver!r})"


# ---------------------------------------------------------------- files in, files out (the `artpose estimate` contract)
def _output_targets(paths: list[Path], output: str | Path | None,
                    output_dir: str | Path | None) -> list[Path | None]:
    """Where each observation's OUT.json goes (None: nowhere), checked before anything is estimated:
    at least one observation, ``output`` (one observation only) or ``output_dir`` (distinct
    stems), never both, and no target that is a folder."""
    from artpose.errors import ConfigError, OutputError

    if not paths:
        raise ConfigError("observations: expected at least one OBS.npz")
    if output is not None and output_dir is not None:
        raise ConfigError("--output and --output-dir: expected one of them, got both")
    if output is not None and len(paths) > 1:
        raise ConfigError(f"--output: expected one observation, got {len(paths)}; use --output-dir DIR for several")
    targets: list[Path | None] = [Path(output) if output is not None else None] * len(paths)
    if output_dir is not None:
        targets = [Path(output_dir) / f"{p.stem}.json" for p in paths]
        if len(set(targets)) != len(targets):
            raise ConfigError("--output-dir: expected observations with distinct file names, some share a stem")
    for target in targets:
        if target is not None and target.is_dir():
            raise OutputError(f"{target}: expected an OUT.json file path, found a folder")
    return targets


def estimate_files(model_path: str | Path, observation_paths: list[str | Path], method: str = "auto",
                   output: str | Path | None = None, output_dir: str | Path | None = None,
                   progress: Any = None, *, intrinsics: Any = None, mask: Any = None, labels: Any = None,
                   init: Any = None, depth_scale: float | None = None, up: Any = None, model_up: Any = None,
                   **options: Any) -> list[tuple[Path, Estimate]]:
    """Load the model once, estimate every observation with ``method`` and write the contract's
    OUT.json: to ``output`` (one observation only), or ``output_dir/<obs stem>.json`` per
    observation, or nowhere (the caller prints). Each path is an input in any file form
    (:func:`artpose.inputs.read_input`; ``intrinsics``, ``mask``, ``labels``, ``init``,
    ``depth_scale``, ``up`` and ``model_up`` apply to every one). Every observation is loaded and checked against the model
    before the first is estimated. ``time_s`` counts the estimation alone.
    ``progress(done, total)`` is called after each observation."""
    from artpose.inputs import read_input
    from artpose.registry import get_method
    from artpose.urdf import load_model

    paths = [Path(p) for p in observation_paths]
    targets = _output_targets(paths, output, output_dir)
    max_observed = options.pop("max_observed_points", MAX_OBSERVED_POINTS)
    model = load_model(model_path)
    run = MethodRun(model, get_method(method, **options), method)
    observations = []  # every observation is loaded and checked before any is estimated: a bad one leaves nothing written
    for path in paths:
        observation = read_input(path, model.link_names, intrinsics=intrinsics, mask=mask, labels=labels, init=init,
                                 depth_scale=depth_scale, up=up, model_up=model_up)
        observation = _checked_observation(observation, model, max_observed)
        if observation.init_root_pose is None and run.needs_init:
            raise _no_init_error(method, f"{path}: ")
        observations.append(observation)
    out = []
    for done, (path, target, observation) in enumerate(zip(paths, targets, observations), start=1):
        result = run(observation)
        if target is not None:
            result.save(target)
        out.append((path, result))
        if progress is not None:
            progress(done, len(paths))
    return out
