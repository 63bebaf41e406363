"""Open3D ICP, point-to-point or point-to-plane, with an optional robust kernel: a local Registrar.

The partial observation is moved onto the full model part (Open3D's *source* is the observed cloud,
its *target* the model part), where every observed point has a true counterpart; the pose found,
model_T_observed, is inverted into target_T_source. Point-to-plane then needs normals only on the
model cloud, estimated once per source and cached. ``direction="source-to-target"`` does the
opposite (full model onto the partial view, normals estimated on the observation each call); it is
kept for comparison: the model's unseen faces find false counterparts in the view.

Correspondence thresholds and robust-kernel widths shrink over a few stages (fractions of the object
scale). The loop is ours, the solve Open3D's: each iteration pairs every moving point with its
nearest fixed point within the stage's threshold (an Open3D KNN index built once per source and cached,
where Open3D's ``registration_icp`` rebuilds its tree on every call), then
``TransformationEstimationPointToPlane`` (with the stage's robust kernel) or ``...PointToPoint``
computes the update. A stage ends after its iterations or as soon as one iteration moves the pose
less than the tolerance; the registration has converged when the very last iteration did. A run
that has not converged (or whose last stage wandered off, see ``divergence_ratio``) is started again
from its pose turned by +-``restart_deg`` about the camera axes through the view's centre, and the
start whose answer fits best (chamfer) is kept (``restart_deg``, off by default).
"""
from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from artpose.errors import ConfigError
from artpose.geometry import NearestNeighbours, axis_angle_matrix, invert_pose, make_pose
from artpose.registration import RegistrationResult, check_clouds
from artpose.options import check_number
from baselines._common import SourceCache, make_result, pose_change, resolve_scale

__all__ = ["IcpStage", "Open3DICP"]

log = logging.getLogger(__name__)
_reg = o3d.pipelines.registration

VARIANTS = ("point-to-plane", "point-to-point")
KERNELS = (None, "tukey", "huber")
DIRECTIONS = ("target-to-source", "source-to-target")


@dataclass(frozen=True)
class IcpStage:
    """One ICP stage: correspondences farther than ``max_distance`` are dropped; ``kernel`` is the
    robust kernel's width (None: plain least squares); both fractions of the scale; at most
    ``max_iterations`` iterations (fewer once one moves the pose less than the tolerance); ``stride`` > 1 keeps every stride-th point of both clouds
    (a cheaper coarse stage)."""

    max_distance: float
    max_iterations: int
    kernel: float | None = None
    stride: int = 1


# a wide, plain stage to close a 30 degree error, then robust stages that shed outliers and
# mislabelled points (tight widths are accurate but have a small basin: they must come last)
DEFAULT_STAGES = (IcpStage(0.2, 10), IcpStage(0.1, 10, 0.02), IcpStage(0.05, 10, 0.01))


@dataclass
class _Fixed:
    """The cloud ICP moves onto, per stage stride: Open3D cloud (with normals for point-to-plane)
    and a nearest-neighbour index over its points (Open3D's tensor KNN, faster per batch
    query than SciPy's cKDTree), built once and queried every iteration."""

    cloud: o3d.geometry.PointCloud
    index: o3d.core.nns.NearestNeighborSearch

    def nearest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Squared distance (m^2) and index of the nearest indexed point of each of ``points``."""
        idx, dist2 = self.index.knn_search(o3d.core.Tensor(np.ascontiguousarray(points)), 1)
        return dist2.numpy()[:, 0], idx.numpy()[:, 0]


@dataclass
class _Run:
    """One run of the stages from one start: the pose it answers (target_T_source), every pose it
    visited (start, then after each stage), iterations, converged, why not, and the answer's
    chamfer (metres, lower is better)."""

    answer: np.ndarray
    trajectory: list[np.ndarray]
    iterations: int
    converged: bool
    message: str
    chamfer: float


@dataclass
class _Prepared:
    """A source cloud made ready once: the fixed side per stride, KD-tree for the scores, scale."""

    fixed: dict[int, _Fixed] | None
    tree: NearestNeighbours
    scale: float


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _thin(points: np.ndarray, max_points: int | None) -> np.ndarray:
    """At most ``max_points`` of ``points``, an even stride through them (deterministic)."""
    if max_points is None or len(points) <= max_points:
        return points
    return points[np.linspace(0, len(points) - 1, max_points).astype(int)]


class Open3DICP:
    """Local ICP refinement of ``init`` (Open3D legacy pipeline).

    variant: "point-to-plane" (model normals estimated from ``normal_neighbours`` nearest points)
        or "point-to-point".
    robust_kernel: "tukey" (default), "huber" or None: the loss of stages that give a kernel width;
        None makes every stage plain least squares. Open3D's point-to-point estimation takes no
        kernel, so point-to-point ignores the stages' widths.
    scale: object size in metres (e.g. the model diagonal); None derives it from the source cloud.
    stages: IcpStage sequence, run in order; ``max_iterations`` caps one run's total (None: their sum).
    tolerance_deg / tolerance: convergence is the last iteration moving the pose less than this
        angle (degrees) and this distance (fraction of the scale).
    max_points: the observed cloud is thinned to at most this many points (even stride), None keeps all.
    divergence_ratio: when the final pose's chamfer (mean observed-to-model distance) exceeds this
        times the best chamfer among the poses after each call, and by more than 1e-6 x the scale
        (below that both are exact fits up to rounding), that better pose is returned and the result says "diverged" (converged False); the
        trajectory still lists every pose visited. None turns the check off.
    restart_deg: a run that did not converge (and found correspondences) is repeated from six
        starts, its pose turned by +-this angle (degrees) about the camera x, y, z axes through
        the view's centre; the answer with the lowest chamfer is kept, ``extras["restarts"]`` says
        how many ran and ``iterations`` counts them all. None (the default) or a ``max_iterations``
        below the stages' sum (a short run was asked for) turns restarts off. Restarts (15 degrees,
        say) help a standalone root registration; off by default: inside icp+gtsam, whose joint
        solve searches root candidates itself, they add time and no accuracy.
    """

    needs_init = True

    def __init__(self, variant: str = "point-to-plane", robust_kernel: str | None = "tukey", *,
                 scale: float | None = None, stages: Sequence[IcpStage] = DEFAULT_STAGES,
                 max_iterations: int | None = None, tolerance_deg: float = 0.05, tolerance: float = 1e-3,
                 normal_neighbours: int = 20, direction: str = "target-to-source",
                 max_points: int | None = 1024, divergence_ratio: float | None = 1.1,
                 restart_deg: float | None = None, name: str | None = None):
        if variant not in VARIANTS:
            raise ConfigError(f"variant: expected one of {VARIANTS}, got {variant!r}")
        if robust_kernel not in KERNELS:
            raise ConfigError(f"robust_kernel: expected one of {KERNELS}, got {robust_kernel!r}")
        if direction not in DIRECTIONS:
            raise ConfigError(f"direction: expected one of {DIRECTIONS}, got {direction!r}")
        for option, value, integer, low, op, none in (
                ("scale", scale, False, 0, ">", True), ("max_iterations", max_iterations, True, 1, ">=", True),
                ("tolerance_deg", tolerance_deg, False, 0, ">=", False), ("tolerance", tolerance, False, 0, ">=", False),
                ("normal_neighbours", normal_neighbours, True, 3, ">=", False),
                ("max_points", max_points, True, 6, ">=", True), ("divergence_ratio", divergence_ratio, False, 1, ">=", True),
                ("restart_deg", restart_deg, False, 0, ">", True)):
            check_number(option, value, integer=integer, low=low, op=op, allow_none=none)
        stages = tuple(stages)
        if not stages or any(s.max_distance <= 0 or s.max_iterations < 1 or s.stride < 1
                             or (s.kernel is not None and s.kernel <= 0) for s in stages):
            raise ConfigError(f"stages: expected stages with positive distance, iterations, stride and kernel width, got {stages}")
        self.variant = variant
        self.robust_kernel = robust_kernel if variant == "point-to-plane" else None
        self.scale = scale
        self.stages = stages
        self.max_iterations = max_iterations or sum(s.max_iterations for s in stages)
        self.tolerance_rad = np.radians(tolerance_deg)
        self.tolerance = tolerance
        self.normal_neighbours = normal_neighbours
        self.direction = direction
        self.max_points = max_points
        self.divergence_ratio = divergence_ratio
        self.restart_deg = restart_deg
        self.min_points = 6 if variant == "point-to-plane" else 3
        default = "icp" if variant == "point-to-plane" else "icp-p2p"
        self.name = name or (default + (f"-{robust_kernel}" if robust_kernel and robust_kernel != "tukey" else "")
                             + ("-plain" if variant == "point-to-plane" and robust_kernel is None else ""))
        self._cache = SourceCache(self._prepare)

    # ------------------------------------------------------------------ preparation
    def _prepare(self, source: np.ndarray) -> _Prepared:
        fixed = self._fixed(source, {s.stride for s in self.stages}) if self.direction == "target-to-source" else None
        return _Prepared(fixed, NearestNeighbours(source), resolve_scale(source, self.scale))

    def _fixed(self, points: np.ndarray, strides: set[int]) -> dict[int, _Fixed]:
        cloud = _cloud(points)
        if self.variant == "point-to-plane":
            self._estimate_normals(cloud)  # on the full cloud: strided copies keep its normals
        out = {}
        for stride in strides:
            part = cloud if stride == 1 else cloud.select_by_index(np.arange(0, len(points), stride))
            index = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.asarray(part.points)))
            index.knn_index()
            out[stride] = _Fixed(part, index)
        return out

    def _estimate_normals(self, cloud: o3d.geometry.PointCloud) -> None:
        k = min(self.normal_neighbours, len(cloud.points))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))

    def _estimation(self, kernel_width: float | None) -> _reg.TransformationEstimation:
        if self.variant == "point-to-point":
            return _reg.TransformationEstimationPointToPoint(False)
        if self.robust_kernel is None or kernel_width is None:
            return _reg.TransformationEstimationPointToPlane()
        loss = _reg.TukeyLoss if self.robust_kernel == "tukey" else _reg.HuberLoss
        return _reg.TransformationEstimationPointToPlane(loss(kernel_width))

    @staticmethod
    def _chamfer(tree: NearestNeighbours, target: np.ndarray, target_T_source: np.ndarray) -> float:
        source_T_target = invert_pose(target_T_source)
        return float(tree.query(target @ source_T_target[:3, :3].T + source_T_target[:3, 3])[0].mean())

    # ------------------------------------------------------------------ registration
    def _iterate(self, moving: dict[int, np.ndarray], fixed: dict[int, _Fixed], pose: np.ndarray,
                 scale: float) -> tuple[np.ndarray, list[np.ndarray], int, str, float, float]:
        """The stages' iterations from ``pose`` (fixed_T_moving): (pose, pose after each stage,
        iterations, failure message or "", last iteration's angle (rad) and shift (m))."""
        trajectory, iterations, message, angle, shift = [], 0, "", np.inf, np.inf
        left = self.max_iterations
        for index, stage in enumerate(self.stages):
            if left <= 0:
                break
            points, target = moving[stage.stride], fixed[stage.stride]
            threshold = stage.max_distance * scale
            estimation = self._estimation(None if stage.kernel is None else stage.kernel * scale)
            for _ in range(min(stage.max_iterations, left)):
                moved = points @ pose[:3, :3].T + pose[:3, 3]
                dist2, idx = target.nearest(moved)
                paired = np.flatnonzero(dist2 < threshold * threshold)
                if len(paired) < self.min_points:
                    message = (f"no correspondences within {threshold:.4g} m at stage {index} "
                               f"({len(paired)} pairs; initial pose too far?)")
                    break
                pairs = o3d.utility.Vector2iVector(np.stack([paired, idx[paired]], axis=1).astype(np.int32))
                delta = np.asarray(estimation.compute_transformation(_cloud(moved), target.cloud, pairs))
                updated = delta @ pose
                angle, shift = pose_change(pose, updated)
                pose, iterations, left = updated, iterations + 1, left - 1
                if angle < self.tolerance_rad and shift < self.tolerance * scale:
                    break  # this stage has settled: on to the next (tighter) one
            if message:
                break
            trajectory.append(pose.copy())
        return pose, trajectory, iterations, message, angle, shift

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None) -> RegistrationResult:
        start = time.perf_counter()
        source, target, target_T_source = check_clouds(source, target, self.min_points, init, needs_init=True)
        prepared = self._cache.get(source)
        view = _thin(target, self.max_points)
        strides = {s.stride for s in self.stages}
        if self.direction == "target-to-source":  # the view moves onto the model part
            moving, fixed = {k: view[::k] for k in strides}, prepared.fixed
        else:  # the model part moves onto the view, whose normals and tree are built per call
            moving, fixed = {k: source[::k] for k in strides}, self._fixed(view, strides)
        # 1. the stages from the init
        run = self._run(moving, fixed, prepared, view, target_T_source)
        iterations, restarts = run.iterations, 0
        # 2. a run that did not settle (or wandered off) starts again from its pose turned by
        #    +-restart_deg about the camera axes through the view's centre; the best fit is kept
        capped = self.max_iterations < sum(s.max_iterations for s in self.stages)  # a short run was asked for
        if not run.converged and not run.message.startswith("no correspondences") and self.restart_deg and not capped:
            for start_pose in self._restarts(run.answer, view.mean(axis=0)):
                other = self._run(moving, fixed, prepared, view, start_pose)
                iterations, restarts = iterations + other.iterations, restarts + 1
                if other.chamfer < run.chamfer:
                    run = _Run(other.answer, run.trajectory + other.trajectory, other.iterations, other.converged,
                               other.message, other.chamfer)
        if run.message:
            log.debug("%s: %s", self.name, run.message)
        return make_result(prepared.tree, target, run.answer, prepared.scale, start,
                           converged=run.converged, iterations=iterations, trajectory=run.trajectory,
                           message=run.message, extras={"scale_m": prepared.scale, "restarts": restarts})

    def _restarts(self, target_T_source: np.ndarray, centre: np.ndarray) -> list[np.ndarray]:
        poses = []
        for axis in np.eye(3):
            for sign in (1.0, -1.0):
                turn = make_pose(axis_angle_matrix(axis, sign * np.radians(self.restart_deg)), np.zeros(3))
                turn[:3, 3] = centre - turn[:3, :3] @ centre
                poses.append(turn @ target_T_source)
        return poses

    def _run(self, moving: dict[int, np.ndarray], fixed: dict[int, _Fixed], prepared: _Prepared,
             view: np.ndarray, target_T_source: np.ndarray) -> "_Run":
        """The stages from one start (target_T_source), checked for convergence and divergence."""
        def as_target_T_source(p: np.ndarray) -> np.ndarray:
            return invert_pose(p) if self.direction == "target-to-source" else p.copy()

        pose = invert_pose(target_T_source) if self.direction == "target-to-source" else target_T_source
        pose, visited, iterations, message, angle, shift = self._iterate(moving, fixed, pose, prepared.scale)
        trajectory = [target_T_source.copy()] + [as_target_T_source(p) for p in visited]
        converged = not message and angle < self.tolerance_rad and shift < self.tolerance * prepared.scale
        if not converged and not message:
            budget = "the iteration budget" if iterations >= self.max_iterations else "the stages"
            message = (f"not converged: the last of {iterations} iterations ({budget}) still moved the pose "
                       f"{np.degrees(angle):.3g} deg / {shift:.3g} m")
        chamfers = [self._chamfer(prepared.tree, view, T) for T in trajectory[1:]] or [np.inf]
        answer, chamfer = trajectory[-1], chamfers[-1]
        if self.divergence_ratio is not None and len(chamfers) > 1:
            # a later stage that leaves the plain fit clearly worse than an earlier pose has wandered
            # off (a small view pulled into another minimum): keep the better earlier pose, flagged.
            # A change below 1e-6 x scale is no divergence: an exact fit's chamfers are rounding
            # noise, whose ratios mean nothing
            best = int(np.argmin(chamfers))
            worse = chamfers[-1] - chamfers[best]
            if (best != len(chamfers) - 1 and chamfers[-1] > self.divergence_ratio * chamfers[best]
                    and worse > 1e-6 * prepared.scale):
                answer, chamfer, converged = trajectory[1 + best], chamfers[best], False
                message = (f"diverged: the final pose fits {chamfers[-1] / chamfers[best]:.2f}x worse (chamfer) "
                           f"than the pose after stage {best + 1}, which is returned")
        return _Run(answer, trajectory, iterations, converged, message, chamfer)

    def __repr__(self) -> str:
        return (f"Open3DICP(variant={self.variant!r}, robust_kernel={self.robust_kernel!r}, scale={self.scale}, "
                f"stages={[(s.max_distance, s.max_iterations, s.kernel) for s in self.stages]}, "
                f"direction={self.direction!r}, max_points={self.max_points}, restart_deg={self.restart_deg})")
