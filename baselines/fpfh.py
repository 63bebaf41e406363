"""FPFH features + RANSAC (Open3D): a global Registrar, no initial pose needed.

Both clouds are voxel down-sampled (voxel a fraction of the object scale), normals estimated within
2 voxels and FPFH features within 5; RANSAC over feature matches, pruned by edge-length and distance
checkers, keeps the pose with most inliers. As in ICP here, the observed cloud is moved onto the
full model part (every observed point has a counterpart there, so the inlier fraction of the right
pose is near 1) and the pose is inverted. The model side (down-sampled cloud, features, KD-tree) is
computed once per source and cached. Runs are seeded (``o3d.utility.random.seed``). Open3D's
RANSAC shares its iterations out between threads as they come free, so with more than one thread
the pose depends on the machine's load (the same seed can give different poses beside other busy
processes); RANSAC therefore runs on ``threads`` (default 1) Open3D threads, which repeats.

Symmetric parts (boxes, plates) have several poses that fit equally well; RANSAC picks one of them,
which counts as a failure against the ground truth. An optional local Registrar composes through
:class:`artpose.registration.GlobalThenLocal`. :class:`FPFHHypotheses` goes further: several seeds'
poses and their 180-degree flips, each refined by ICP, the one kept that fits best while putting
the fewest model points in space the camera saw through.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from artpose.errors import ConfigError, RegistrationError
from artpose.geometry import NearestNeighbours, axis_angle_matrix, invert_pose, make_pose, transform_points
from artpose.registration import RegistrationResult, check_clouds, register_with_normals
from baselines._common import SourceCache, make_result, resolve_scale

__all__ = ["FPFHRansac", "FPFHHypotheses", "free_space_fraction", "principal_flips"]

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
    threads: Open3D threads of the RANSAC step (1: the same seed gives the same pose on a loaded
        machine; more threads are faster alone but not repeatable; 0 = Open3D's default).
    """

    needs_init = False

    def __init__(self, seed: int = 0, *, scale: float | None = None, voxel: float = 0.05,
                 max_iterations: int = 100_000, confidence: float = 0.999, min_fitness: float = 0.3,
                 mutual_filter: bool = False, name: str = "fpfh-ransac", threads: int = 1):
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
        self.threads = int(threads)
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

    def _ransac(self, prepared: _Prepared, observed: _Features, seed: int) -> _reg.RegistrationResult:
        distance = 1.5 * self.voxel * prepared.scale
        previous = o3d.utility.get_max_threads()
        if self.threads:
            o3d.utility.set_max_threads(self.threads)
        try:
            o3d.utility.random.seed(seed)
            return _reg.registration_ransac_based_on_feature_matching(
                observed.cloud, prepared.model.cloud, observed.features, prepared.model.features,
                self.mutual_filter, distance, _reg.TransformationEstimationPointToPoint(False), 3,
                [_reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), _reg.CorrespondenceCheckerBasedOnDistance(distance)],
                _reg.RANSACConvergenceCriteria(self.max_iterations, self.confidence))
        finally:
            o3d.utility.set_max_threads(previous)

    def hypotheses(self, source: np.ndarray, target: np.ndarray, seeds: Sequence[int]) -> list[tuple[np.ndarray, float]]:
        """The best RANSAC pose of each seed: (target_T_source, RANSAC inlier fraction) per seed,
        the observed features computed once."""
        source, target, _ = check_clouds(source, target, self.min_points)
        prepared = self._cache.get(source)
        observed = self._features(target, self.voxel * prepared.scale, "target")
        out = []
        for seed in seeds:
            result = self._ransac(prepared, observed, int(seed))
            out.append((invert_pose(np.asarray(result.transformation)), float(result.fitness)))
        return out

    @property
    def uses_source_normals(self) -> bool:
        """True when the refiner takes source normals (they are passed on to it)."""
        return bool(getattr(self.refiner, "uses_source_normals", False))

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None, source_normals: np.ndarray | None = None) -> RegistrationResult:
        """``init`` is accepted for the protocol's sake (checked, then ignored: this is global);
        ``source_normals`` go to a refiner that takes them (:func:`artpose.registration.register_with_normals`)."""
        start = time.perf_counter()
        source, target, _ = check_clouds(source, target, self.min_points, init)
        prepared = self._cache.get(source)
        voxel = self.voxel * prepared.scale
        observed = self._features(target, voxel, "target")
        result = self._ransac(prepared, observed, self.seed)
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


# ---------------------------------------------------------------- several hypotheses, refined and scored
def principal_flips(target_T_source: np.ndarray, source: np.ndarray) -> list[np.ndarray]:
    """``target_T_source`` and its three 180-degree turns about the source's principal axes through
    its centroid: the poses a box, a slab or a frame is confused with."""
    centre = source.mean(axis=0)
    _, _, axes = np.linalg.svd(source - centre, full_matrices=False)
    poses = [target_T_source]
    for axis in axes:
        flip = make_pose(axis_angle_matrix(axis, np.pi), np.zeros(3))
        flip[:3, 3] = centre - flip[:3, :3] @ centre
        poses.append(target_T_source @ flip)
    return poses


def free_space_fraction(source: np.ndarray, target: np.ndarray, target_T_source: np.ndarray,
                        margin: float) -> float:
    """Fraction of the moved source points that lie in space the camera saw through: along
    (nearly) the ray of an observed point but more than ``margin`` metres nearer the camera than
    it. The camera sits at the target frame's origin (any viewing axis). A pose that explains the
    observed points with a model that should have hidden them scores high; lower is better. The
    ray spacing is measured between distinct rays (repeated target points count once); with fewer
    than two distinct rays there is no spacing and the fraction is 0."""
    moved = transform_points(target_T_source, source)
    ranges_t = np.linalg.norm(target, axis=1)
    ranges_m = np.linalg.norm(moved, axis=1)
    directions = target / ranges_t[:, None]
    distinct = np.unique(directions, axis=0)
    if len(distinct) < 2:
        return 0.0
    # angular step between neighbouring observed rays
    spacing = float(np.median(cKDTree(distinct).query(distinct, k=2)[0][:, 1]))
    rays = cKDTree(directions)
    dist, idx = rays.query(moved / np.maximum(ranges_m, 1e-12)[:, None], distance_upper_bound=2.0 * spacing)
    on_ray = np.isfinite(dist)
    in_front = ranges_m[on_ray] < ranges_t[idx[on_ray]] - margin
    return float(in_front.sum() / len(moved))


class FPFHHypotheses:
    """Global registration from several FPFH + RANSAC hypotheses, each refined locally and scored by
    its fit and by the free space it would violate.

    Each of ``runs`` RANSAC seeds (seed, seed + 1, ...) gives its best pose; each pose and, with
    ``flips``, its 180-degree turns about the source's principal axes (symmetric boxes and slabs
    match those as well as the truth) is refined by ``refiner`` (default: point-to-plane ICP); the
    answer minimises chamfer / scale + ``free_space_weight`` x :func:`free_space_fraction` (margin
    ``free_space_margin`` x scale, a quarter of the source points). ``iterations`` counts the
    refinements' iterations; ``extras`` holds the candidates' scores.
    """

    needs_init = False

    def __init__(self, seed: int = 0, *, runs: int = 3, flips: bool = True, scale: float | None = None,
                 voxel: float = 0.05, max_iterations: int = 30_000, refiner=None,
                 free_space_weight: float = 0.05, free_space_margin: float = 0.02,
                 name: str = "fpfh-multi+icp"):
        if runs < 1 or free_space_weight < 0 or free_space_margin <= 0:
            raise ConfigError(f"runs >= 1, free_space_weight >= 0, free_space_margin > 0 expected, "
                              f"got {runs}, {free_space_weight}, {free_space_margin}")
        from baselines.icp import Open3DICP

        self.seed, self.runs, self.flips, self.scale = int(seed), runs, flips, scale
        self.ransac = FPFHRansac(seed, scale=scale, voxel=voxel, max_iterations=max_iterations)
        self.refiner = refiner if refiner is not None else Open3DICP(scale=scale)
        self.free_space_weight, self.free_space_margin = free_space_weight, free_space_margin
        self.name = name

    @property
    def uses_source_normals(self) -> bool:
        """True when the refiner takes source normals (they are passed on to it)."""
        return bool(getattr(self.refiner, "uses_source_normals", False))

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None, source_normals: np.ndarray | None = None) -> RegistrationResult:
        """``init`` is accepted for the protocol's sake (checked, then ignored: this is global);
        ``source_normals`` go to a refiner that takes them (:func:`artpose.registration.register_with_normals`)."""
        start = time.perf_counter()
        source, target, _ = check_clouds(source, target, self.ransac.min_points, init)
        scale = resolve_scale(source, self.scale)
        starts = []
        for pose, _ in self.ransac.hypotheses(source, target, range(self.seed, self.seed + self.runs)):
            starts += principal_flips(pose, source) if self.flips else [pose]
        sparse = source[::4]
        best, best_score, scores, iterations = None, np.inf, [], 0
        for pose in starts:
            refined = register_with_normals(self.refiner, source, target, pose, source_normals)
            iterations += refined.iterations
            free = free_space_fraction(sparse, target, refined.target_T_source, self.free_space_margin * scale)
            score = refined.chamfer_m / scale + self.free_space_weight * free
            scores.append({"chamfer_m": refined.chamfer_m, "free_space_fraction": free, "score": score})
            if score < best_score:
                best, best_score = refined, score
        chosen = int(np.argmin([c["score"] for c in scores]))
        best.iterations, best.time_s = iterations, time.perf_counter() - start
        best.trajectory = [starts[chosen]] + (best.trajectory or [])
        best.extras.update(candidates=scores, chosen=chosen, scale_m=scale)
        return best

    def __repr__(self) -> str:
        return (f"FPFHHypotheses(seed={self.seed}, runs={self.runs}, flips={self.flips}, "
                f"free_space_weight={self.free_space_weight}, refiner={self.refiner!r})")
