"""FPFH features + RANSAC (Open3D): a global Registrar, no initial pose needed.

Both clouds are voxel down-sampled (voxel a fraction of the object scale), normals estimated within
2 voxels and FPFH features within 5; RANSAC over feature matches, pruned by edge-length and distance
checkers, keeps the pose with most inliers. As in ICP here, the observed cloud is moved onto the
full model part (every observed point has a counterpart there, so the inlier fraction of the right
pose is near 1) and the pose is inverted. The model side (down-sampled cloud, features, KD-tree) is
computed once per source and cached. Runs are seeded (``o3d.utility.random.seed``); Open3D's
RANSAC draws per thread, so the same seed gives the same pose at a fixed thread count.

Symmetric parts (boxes, plates) have several poses that fit equally well; RANSAC picks one of them,
which counts as a failure against the ground truth. An optional local Registrar composes through
:class:`artpose.registration.GlobalThenLocal`.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from artpose.errors import ConfigError, RegistrationError
from artpose.geometry import NearestNeighbours, invert_pose
from artpose.registration import RegistrationResult, check_clouds
from baselines._common import SourceCache, make_result, resolve_scale

__all__ = ["FPFHRansac"]

log = logging.getLogger(__name__)
_reg = o3d.pipelines.registration


@dataclass
class _Features:
    cloud: o3d.geometry.PointCloud
    features: _reg.Feature


@dataclass
class _Prepared:
    model: _Features
    tree: NearestNeighbours
    scale: float


class FPFHRansac:
    """Global registration from FPFH feature matches and RANSAC.

    seed: RANSAC's random seed. scale: object size in metres (None: the source diagonal).
    voxel: down-sampling voxel as a fraction of the scale; features and thresholds follow it.
    max_iterations / confidence: RANSAC's stopping rule.
    The result's ``iterations`` is 0: Open3D does not report how many RANSAC hypotheses it drew
    (``extras["ransac_max_iterations"]`` holds the budget).
    min_fitness: a best pose whose inlier fraction (observed points within the inlier distance of
        the model) is below this is reported as not converged.
    """

    needs_init = False

    def __init__(self, seed: int = 0, *, scale: float | None = None, voxel: float = 0.05,
                 max_iterations: int = 100_000, confidence: float = 0.999, min_fitness: float = 0.3,
                 mutual_filter: bool = False, name: str = "fpfh-ransac"):
        if voxel <= 0 or max_iterations < 1 or not 0 < confidence <= 1:
            raise ConfigError(f"voxel > 0, max_iterations >= 1, 0 < confidence <= 1 expected, "
                              f"got {voxel}, {max_iterations}, {confidence}")
        self.seed = int(seed)
        self.scale = scale
        self.voxel = voxel
        self.max_iterations = max_iterations
        self.confidence = confidence
        self.min_fitness = min_fitness
        self.mutual_filter = mutual_filter
        self.name = name
        self.min_points = 10
        self._cache = SourceCache(self._prepare)

    def _features(self, points: np.ndarray, voxel: float, name: str) -> _Features:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
        if len(cloud.points) < self.min_points:
            raise RegistrationError(
                f"{name}: expected at least {self.min_points} points after down-sampling to a {voxel:.4g} m "
                f"voxel, got {len(cloud.points)}; the cloud is too small or too sparse for FPFH")
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        features = _reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return _Features(cloud, features)

    def _prepare(self, source: np.ndarray) -> _Prepared:
        scale = resolve_scale(source, self.scale)
        return _Prepared(self._features(source, self.voxel * scale, "source"), NearestNeighbours(source), scale)

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None) -> RegistrationResult:
        """``init`` is accepted for the protocol's sake (checked, then ignored: this is global)."""
        start = time.perf_counter()
        source, target, _ = check_clouds(source, target, self.min_points, init)
        prepared = self._cache.get(source)
        voxel = self.voxel * prepared.scale
        observed = self._features(target, voxel, "target")
        distance = 1.5 * voxel
        o3d.utility.random.seed(self.seed)
        result = _reg.registration_ransac_based_on_feature_matching(
            observed.cloud, prepared.model.cloud, observed.features, prepared.model.features,
            self.mutual_filter, distance, _reg.TransformationEstimationPointToPoint(False), 3,
            [_reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), _reg.CorrespondenceCheckerBasedOnDistance(distance)],
            _reg.RANSACConvergenceCriteria(self.max_iterations, self.confidence))
        model_T_observed = np.asarray(result.transformation)
        converged, message = True, ""
        if len(result.correspondence_set) == 0:
            converged, message = False, "RANSAC found no pose with inliers (features did not match)"
        elif result.fitness < self.min_fitness:
            converged = False
            message = f"best RANSAC pose explains only {result.fitness:.2f} of the observed points (< {self.min_fitness})"
        if message:
            log.debug("%s: %s", self.name, message)
        return make_result(prepared.tree, target, invert_pose(model_T_observed), prepared.scale, start,
                           converged=converged, iterations=0, message=message,
                           extras={"scale_m": prepared.scale, "ransac_fitness": float(result.fitness),
                                   "voxel_m": voxel, "ransac_max_iterations": self.max_iterations})

    def __repr__(self) -> str:
        return f"FPFHRansac(seed={self.seed}, scale={self.scale}, voxel={self.voxel}, max_iterations={self.max_iterations})"
