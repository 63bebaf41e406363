"""Open3D ICP, point-to-point or point-to-plane, with an optional robust kernel: a local Registrar.

The partial observation is moved onto the full model part (Open3D's *source* is the observed cloud,
its *target* the model part), where every observed point has a true counterpart; the pose found,
model_T_observed, is inverted into target_T_source. Point-to-plane then needs normals only on the
model cloud, estimated once per source and cached. ``direction="source-to-target"`` does the
opposite (full model onto the partial view, normals estimated on the observation each call); it is
kept for comparison (docs/benchmarks.md, "Root registration").

Correspondence thresholds and robust-kernel widths shrink over a few stages (fractions of the object
scale). Each stage is one Open3D call of a fixed number of iterations (relative criteria off), so
the iteration count is exact; every call's pose goes into the trajectory, and the very last
iteration runs as a call of its own: the registration has converged when that iteration moved the
pose less than the tolerance.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from artpose.errors import ConfigError
from artpose.geometry import NearestNeighbours, invert_pose
from artpose.registration import RegistrationResult, check_clouds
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
    robust kernel's width (None: plain least squares); both fractions of the scale; exactly
    ``max_iterations`` Open3D iterations; ``stride`` > 1 keeps every stride-th point of both clouds
    (a cheaper coarse stage)."""

    max_distance: float
    max_iterations: int
    kernel: float | None = None
    stride: int = 1


# a wide, plain stage to close a 30 degree error, then robust stages that shed outliers and
# mislabelled points (tight widths are accurate but have a small basin: they must come last)
DEFAULT_STAGES = (IcpStage(0.2, 10), IcpStage(0.1, 10, 0.02), IcpStage(0.05, 10, 0.01))


@dataclass
class _Prepared:
    """A source cloud made ready once: Open3D clouds with normals (one per stage stride), KD-tree, scale."""

    clouds: dict[int, o3d.geometry.PointCloud]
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
    stages: IcpStage sequence, run in order; ``max_iterations`` caps the total (None: their sum).
    tolerance_deg / tolerance: convergence is the last iteration moving the pose less than this
        angle (degrees) and this distance (fraction of the scale).
    max_points: the observed cloud is thinned to at most this many points (even stride), None keeps all.
    divergence_ratio: when the final pose's chamfer (mean observed-to-model distance) exceeds this
        times the best chamfer among the poses after each call, that better pose is returned and the
        result says "diverged" (converged False); the trajectory still lists every pose visited.
        None turns the check off.
    """

    needs_init = True

    def __init__(self, variant: str = "point-to-plane", robust_kernel: str | None = "tukey", *,
                 scale: float | None = None, stages: Sequence[IcpStage] = DEFAULT_STAGES,
                 max_iterations: int | None = None, tolerance_deg: float = 0.05, tolerance: float = 1e-3,
                 normal_neighbours: int = 20, direction: str = "target-to-source",
                 max_points: int | None = 1024, divergence_ratio: float | None = 1.1,
                 name: str | None = None):
        if variant not in VARIANTS:
            raise ConfigError(f"variant: expected one of {VARIANTS}, got {variant!r}")
        if robust_kernel not in KERNELS:
            raise ConfigError(f"robust_kernel: expected one of {KERNELS}, got {robust_kernel!r}")
        if direction not in DIRECTIONS:
            raise ConfigError(f"direction: expected one of {DIRECTIONS}, got {direction!r}")
        stages = tuple(stages)
        if not stages or any(s.max_distance <= 0 or s.max_iterations < 1 or s.stride < 1
                             or (s.kernel is not None and s.kernel <= 0) for s in stages):
            raise ConfigError(f"stages: expected stages with positive distance, iterations, stride and kernel width, got {stages}")
        if max_iterations is not None and max_iterations < 1:
            raise ConfigError(f"max_iterations: expected at least 1, got {max_iterations}")
        if divergence_ratio is not None and divergence_ratio < 1.0:
            raise ConfigError(f"divergence_ratio: expected None or a ratio >= 1, got {divergence_ratio}")
        if normal_neighbours < 3 or (max_points is not None and max_points < 6):
            raise ConfigError(f"normal_neighbours >= 3 and max_points >= 6 expected, got {normal_neighbours}, {max_points}")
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
        self.min_points = 6 if variant == "point-to-plane" else 3
        default = "icp" if variant == "point-to-plane" else "icp-p2p"
        self.name = name or (default + (f"-{robust_kernel}" if robust_kernel and robust_kernel != "tukey" else "")
                             + ("-plain" if variant == "point-to-plane" and robust_kernel is None else ""))
        self._cache = SourceCache(self._prepare)

    # ------------------------------------------------------------------ preparation
    def _prepare(self, source: np.ndarray) -> _Prepared:
        cloud = _cloud(source)
        if self.variant == "point-to-plane" and self.direction == "target-to-source":
            self._estimate_normals(cloud)  # on the full cloud: strided copies keep its normals
        clouds = {1: cloud}
        for stride in {s.stride for s in self.stages} - {1}:
            clouds[stride] = cloud.select_by_index(np.arange(0, len(source), stride))
        return _Prepared(clouds, NearestNeighbours(source), resolve_scale(source, self.scale))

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

    def _plan(self) -> list[tuple[int, IcpStage, int]]:
        """(stage index, stage, iterations) of each Open3D call within the iteration budget; the
        last iteration of all is a call of its own, so its motion tells convergence."""
        calls, left = [], self.max_iterations
        for index, stage in enumerate(self.stages):
            n = min(stage.max_iterations, left)
            if n > 0:
                calls.append((index, stage, n))
            left -= n
        index, stage, n = calls[-1]
        if n > 1:
            calls[-1:] = [(index, stage, n - 1), (index, stage, 1)]
        return calls

    @staticmethod
    def _chamfer(tree: NearestNeighbours, target: np.ndarray, target_T_source: np.ndarray) -> float:
        source_T_target = invert_pose(target_T_source)
        return float(tree.query(target @ source_T_target[:3, :3].T + source_T_target[:3, 3])[0].mean())

    # ------------------------------------------------------------------ registration
    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None) -> RegistrationResult:
        start = time.perf_counter()
        source, target, target_T_source = check_clouds(source, target, self.min_points, init, needs_init=True)
        prepared = self._cache.get(source)
        observed = {1: _cloud(_thin(target, self.max_points))}
        if self.direction == "source-to-target" and self.variant == "point-to-plane":
            self._estimate_normals(observed[1])
        for stride in {s.stride for s in self.stages} - {1}:
            observed[stride] = observed[1].select_by_index(np.arange(0, len(observed[1].points), stride))

        def as_target_T_source(p: np.ndarray) -> np.ndarray:
            return invert_pose(p) if self.direction == "target-to-source" else p.copy()

        pose = invert_pose(target_T_source) if self.direction == "target-to-source" else target_T_source
        trajectory = [as_target_T_source(pose)]
        iterations, message, angle, shift = 0, "", np.inf, np.inf
        for index, stage, n in self._plan():
            model, view = prepared.clouds[stage.stride], observed[stage.stride]
            moving, fixed = (view, model) if self.direction == "target-to-source" else (model, view)
            threshold = stage.max_distance * prepared.scale
            kernel = None if stage.kernel is None else stage.kernel * prepared.scale
            # relative criteria 0: Open3D runs exactly n iterations, so the count is exact
            result = _reg.registration_icp(moving, fixed, threshold, pose, self._estimation(kernel),
                                           _reg.ICPConvergenceCriteria(0.0, 0.0, n))
            if result.fitness == 0.0:
                message = f"no correspondences within {threshold:.4g} m at stage {index} (initial pose too far?)"
                break
            iterations += n
            angle, shift = pose_change(pose, result.transformation)
            pose = np.asarray(result.transformation)
            trajectory.append(as_target_T_source(pose))
        converged = not message and angle < self.tolerance_rad and shift < self.tolerance * prepared.scale
        if not converged and not message:
            budget = "the iteration budget" if self.max_iterations < sum(s.max_iterations for s in self.stages) else "the stages"
            message = (f"not converged: the last of {iterations} iterations ({budget}) still moved the pose "
                       f"{np.degrees(angle):.3g} deg / {shift:.3g} m")
        answer = trajectory[-1]
        if self.divergence_ratio is not None and len(trajectory) > 2:
            # a later stage that leaves the plain fit clearly worse than an earlier pose has wandered
            # off (a small view pulled into another minimum): keep the better earlier pose, flagged
            view = np.asarray(observed[1].points)
            chamfers = [self._chamfer(prepared.tree, view, T) for T in trajectory[1:]]
            best = int(np.argmin(chamfers))
            if best != len(chamfers) - 1 and chamfers[-1] > self.divergence_ratio * chamfers[best]:
                answer = trajectory[1 + best]
                converged = False
                message = (f"diverged: the final pose fits {chamfers[-1] / chamfers[best]:.2f}x worse (chamfer) "
                           f"than the pose after call {best + 1}, which is returned")
        if message:
            log.debug("%s: %s", self.name, message)
        return make_result(prepared.tree, target, answer, prepared.scale, start,
                           converged=converged, iterations=iterations, trajectory=trajectory,
                           message=message, extras={"scale_m": prepared.scale})

    def __repr__(self) -> str:
        return (f"Open3DICP(variant={self.variant!r}, robust_kernel={self.robust_kernel!r}, scale={self.scale}, "
                f"stages={[(s.max_distance, s.max_iterations, s.kernel) for s in self.stages]}, "
                f"direction={self.direction!r})")
