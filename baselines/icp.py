"""Open3D ICP, point-to-point or point-to-plane, with an optional robust kernel: a local Registrar.

The partial observation is moved onto the full model part (Open3D's *source* is the observed cloud,
its *target* the model part), where every observed point has a true counterpart; the pose found,
model_T_observed, is inverted into target_T_source. Point-to-plane then needs normals only on the
model cloud, estimated once per source and cached. ``direction="source-to-target"`` does the
opposite (full model onto the partial view, normals estimated on the observation each call); it is
kept for comparison (docs/benchmarks.md, "Root registration").

Correspondence thresholds shrink over a few stages (fractions of the object scale). Each stage runs
in chunks of a fixed number of Open3D iterations, so the iteration count is exact and every chunk's
pose goes into the trajectory; a stage ends when a chunk moves the pose less than the tolerance.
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
    """One ICP stage: correspondences farther than ``max_distance`` (fraction of the scale) are
    dropped; at most ``max_iterations`` Open3D iterations."""

    max_distance: float
    max_iterations: int


DEFAULT_STAGES = (IcpStage(0.1, 10), IcpStage(0.02, 10))


@dataclass
class _Prepared:
    """A source cloud made ready once: Open3D cloud with normals, KD-tree, scale."""

    cloud: o3d.geometry.PointCloud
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

    variant: "point-to-plane" (normals estimated from ``normal_neighbours`` nearest points) or
        "point-to-point".
    robust_kernel: None, "tukey" or "huber", with scale ``kernel_scale`` x the stage's threshold.
    scale: object size in metres (e.g. the model diagonal); None derives it from the source cloud.
    stages: IcpStage sequence, thresholds decreasing; ``max_iterations`` caps the total (None: the
        stages' sum).
    chunk: Open3D iterations per call (the trajectory's resolution).
    tolerance_deg / tolerance: a chunk moving the pose less than this angle (degrees) and this
        distance (fraction of the scale) ends a stage; the last stage ending so is convergence.
    """

    needs_init = True

    def __init__(self, variant: str = "point-to-plane", robust_kernel: str | None = None, *,
                 scale: float | None = None, stages: Sequence[IcpStage] = DEFAULT_STAGES,
                 max_iterations: int | None = None, chunk: int = 3, kernel_scale: float = 0.5,
                 tolerance_deg: float = 0.1, tolerance: float = 1e-3, normal_neighbours: int = 20,
                 direction: str = "target-to-source", max_points: int | None = 1024,
                 name: str | None = None):
        if variant not in VARIANTS:
            raise ConfigError(f"variant: expected one of {VARIANTS}, got {variant!r}")
        if robust_kernel not in KERNELS:
            raise ConfigError(f"robust_kernel: expected one of {KERNELS}, got {robust_kernel!r}")
        if direction not in DIRECTIONS:
            raise ConfigError(f"direction: expected one of {DIRECTIONS}, got {direction!r}")
        stages = tuple(stages)
        if not stages or any(s.max_distance <= 0 or s.max_iterations < 1 for s in stages):
            raise ConfigError(f"stages: expected at least one stage with positive distance and iterations, got {stages}")
        if max_iterations is not None and max_iterations < 1:
            raise ConfigError(f"max_iterations: expected at least 1, got {max_iterations}")
        if robust_kernel and variant == "point-to-point":
            raise ConfigError("robust_kernel: Open3D's point-to-point estimation takes no kernel; "
                              "expected variant='point-to-plane' with a robust kernel")
        if chunk < 1 or normal_neighbours < 3 or kernel_scale <= 0:
            raise ConfigError("chunk >= 1, normal_neighbours >= 3 and kernel_scale > 0 expected, "
                              f"got {chunk}, {normal_neighbours}, {kernel_scale}")
        self.variant = variant
        self.robust_kernel = robust_kernel
        self.scale = scale
        self.stages = stages
        self.max_iterations = max_iterations or sum(s.max_iterations for s in stages)
        self.chunk = chunk
        self.kernel_scale = kernel_scale
        self.tolerance_rad = np.radians(tolerance_deg)
        self.tolerance = tolerance
        self.normal_neighbours = normal_neighbours
        self.direction = direction
        self.max_points = max_points
        self.min_points = 6 if variant == "point-to-plane" else 3
        default = "icp" if variant == "point-to-plane" else "icp-p2p"
        self.name = name or (default + (f"-{robust_kernel}" if robust_kernel else ""))
        self._cache = SourceCache(self._prepare)

    # ------------------------------------------------------------------ preparation
    def _prepare(self, source: np.ndarray) -> _Prepared:
        cloud = _cloud(source)
        if self.variant == "point-to-plane" and self.direction == "target-to-source":
            self._estimate_normals(cloud)
        return _Prepared(cloud, NearestNeighbours(source), resolve_scale(source, self.scale))

    def _estimate_normals(self, cloud: o3d.geometry.PointCloud) -> None:
        k = min(self.normal_neighbours, len(cloud.points))
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))

    def _estimation(self, threshold: float) -> _reg.TransformationEstimation:
        kernel = None
        if self.robust_kernel == "tukey":
            kernel = _reg.TukeyLoss(self.kernel_scale * threshold)
        elif self.robust_kernel == "huber":
            kernel = _reg.HuberLoss(self.kernel_scale * threshold)
        if self.variant == "point-to-point":
            return _reg.TransformationEstimationPointToPoint(False)
        return _reg.TransformationEstimationPointToPlane(kernel) if kernel else _reg.TransformationEstimationPointToPlane()

    # ------------------------------------------------------------------ registration
    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None) -> RegistrationResult:
        start = time.perf_counter()
        source, target, target_T_source = check_clouds(source, target, self.min_points, init, needs_init=True)
        prepared = self._cache.get(source)
        observed = _cloud(_thin(target, self.max_points))
        if self.direction == "target-to-source":
            moving, fixed, pose = observed, prepared.cloud, invert_pose(target_T_source)
        else:
            if self.variant == "point-to-plane":
                self._estimate_normals(observed)
            moving, fixed, pose = prepared.cloud, observed, target_T_source

        def as_target_T_source(p: np.ndarray) -> np.ndarray:
            return invert_pose(p) if self.direction == "target-to-source" else p.copy()

        trajectory = [as_target_T_source(pose)]
        iterations, stage_done, message = 0, False, ""
        for index, stage in enumerate(self.stages):
            threshold = stage.max_distance * prepared.scale
            estimation = self._estimation(threshold)
            stage_iterations, stage_done = 0, False
            while stage_iterations < stage.max_iterations and iterations < self.max_iterations:
                n = min(self.chunk, stage.max_iterations - stage_iterations, self.max_iterations - iterations)
                # relative criteria 0: Open3D runs exactly n iterations, so the count is exact
                result = _reg.registration_icp(moving, fixed, threshold, pose, estimation,
                                               _reg.ICPConvergenceCriteria(0.0, 0.0, n))
                if result.fitness == 0.0:
                    message = (f"no correspondences within {threshold:.4g} m at stage {index} "
                               "(initial pose too far?)")
                    break
                iterations += n
                stage_iterations += n
                angle, shift = pose_change(pose, result.transformation)
                pose = np.asarray(result.transformation)
                trajectory.append(as_target_T_source(pose))
                if angle < self.tolerance_rad and shift < self.tolerance * prepared.scale:
                    stage_done = True
                    break
            if message:
                break
            if not stage_done and iterations >= self.max_iterations:
                message = (f"iteration budget ({self.max_iterations}) spent at stage {index} "
                           f"(threshold {threshold:.4g} m) before the pose settled")
                break
        converged = stage_done and not message and index == len(self.stages) - 1
        if not converged and not message:
            message = f"last stage did not settle within {self.stages[-1].max_iterations} iterations"
        final_threshold = self.stages[-1].max_distance * prepared.scale
        return make_result(prepared.tree, target, as_target_T_source(pose), final_threshold, start,
                           converged=converged, iterations=iterations, trajectory=trajectory,
                           message=message, extras={"scale_m": prepared.scale})

    def __repr__(self) -> str:
        return (f"Open3DICP(variant={self.variant!r}, robust_kernel={self.robust_kernel!r}, "
                f"scale={self.scale}, stages={[(s.max_distance, s.max_iterations) for s in self.stages]}, "
                f"direction={self.direction!r})")
