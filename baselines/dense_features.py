"""Local features shared by the dense (A-NCSH-style) and keypoint (OMAD-style) rows.

Clouds are voxel-downsampled with a voxel that follows the part's size, given normals (observed
clouds: oriented towards the camera at the origin; model clouds: away from the part's centroid)
and described by Open3D's 33-bin FPFH. :func:`model_features` caches the model side per model
object, :func:`observed_parts` splits an observation into per-part clouds through the link labels.
"""
from __future__ import annotations

import logging
import weakref
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from artpose.errors import ObservationError, RegistrationError
from artpose.geometry import bounding_box_diagonal
from artpose.model import ArticulatedObject
from artpose.observation import Observation

__all__ = ["PartCloud", "part_voxel", "describe", "model_features", "clear_feature_cache", "observed_parts",
           "feature_matches", "farthest_point_sampling", "kabsch", "ransac_rigid", "RansacFit",
           "synthetic_observation"]

log = logging.getLogger(__name__)


@dataclass
class PartCloud:
    """A downsampled cloud of one part: points (N, 3) metres, unit normals (N, 3), FPFH (N, 33)."""

    points: np.ndarray
    normals: np.ndarray
    features: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        return f"PartCloud(points={len(self.points)})"


def _configure(cls, config, options: dict):
    """``config`` (or the defaults of dataclass ``cls``) with ``options`` replaced; an unknown
    option raises ConfigError naming the accepted ones."""
    import dataclasses

    from artpose.errors import ConfigError

    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown options {unknown}; expected some of {sorted(names)}")
    return dataclasses.replace(config or cls(), **options)


def part_voxel(object_diagonal: float, part_diagonal: float, divisions: float = 30.0) -> float:
    """Voxel (metres) for a part: 1/divisions of the object's diagonal, smaller for small parts
    so that a thin temple or a knob still keeps ~12 voxels across."""
    voxel = object_diagonal / divisions
    if part_diagonal > 0:
        voxel = min(voxel, part_diagonal / 12.0)
    return max(voxel, object_diagonal / (4.0 * divisions))


def _to_o3d(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def describe(points: np.ndarray, voxel: float, viewpoint: np.ndarray | None = None) -> PartCloud:
    """Downsample ``points`` on a ``voxel`` grid, estimate normals and FPFH features.

    viewpoint: normals are flipped towards it (the camera origin for observed clouds); None flips
    them away from the cloud's centroid (closed model surfaces).
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise RegistrationError(f"points: expected a finite (N, 3) array, got shape {points.shape}")
    pcd = _to_o3d(points).voxel_down_sample(voxel) if len(points) else _to_o3d(points)
    if len(pcd.points) < 3:
        return PartCloud(np.asarray(pcd.points).reshape(-1, 3), np.zeros((len(pcd.points), 3)),
                         np.zeros((len(pcd.points), 33)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    down = np.asarray(pcd.points)
    normals = np.asarray(pcd.normals).copy()
    if viewpoint is None:
        outward = down - down.mean(axis=0)
    else:
        outward = np.asarray(viewpoint, dtype=float) - down
    normals[np.einsum("ij,ij->i", normals, outward) < 0] *= -1.0
    pcd.normals = o3d.utility.Vector3dVector(normals)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100))
    return PartCloud(down.copy(), normals, np.asarray(fpfh.data).T.copy())


@dataclass
class ModelFeatures:
    """Per part (in part order): its dense surface sample in the part frame (metres) with unit
    normals, its described downsampled cloud, and the voxel used. Parts without geometry have
    empty arrays."""

    samples: list[np.ndarray]
    normals: list[np.ndarray]
    clouds: list[PartCloud]
    voxels: list[float]


_CACHE: "weakref.WeakKeyDictionary[ArticulatedObject, dict]" = weakref.WeakKeyDictionary()


def model_features(model: ArticulatedObject, points_per_part: int = 2000, seed: int = 0,
                   divisions: float = 30.0) -> ModelFeatures:
    """Described model clouds of every part at q = 0 in the part frame; cached per model object."""
    key = (points_per_part, seed, divisions)
    per_model = _CACHE.setdefault(model, {})
    if key in per_model:
        return per_model[key]
    rng = np.random.default_rng(seed)
    samples, clouds, voxels, normals = [], [], [], []
    for part in model.parts:
        pts, nrm = part.mesh.sample_with_normals(points_per_part, rng)
        part_diag = bounding_box_diagonal(pts) if len(pts) else 0.0
        voxel = part_voxel(model.diagonal, part_diag, divisions)
        clouds.append(describe(pts, voxel) if len(pts) else PartCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 33))))
        samples.append(pts)
        normals.append(nrm)
        voxels.append(voxel)
    out = ModelFeatures(samples, normals, clouds, voxels)
    per_model[key] = out
    return out


def clear_feature_cache() -> None:
    """Forget every cached model's features (benchmarks time the cold path with it)."""
    _CACHE.clear()


def observed_parts(model: ArticulatedObject, observation: Observation) -> list[np.ndarray]:
    """The observation's camera-frame points grouped by model part (part order; empty when unseen)."""
    observation.check_against(model.link_names)
    observation.require_labels("the dense and keypoint methods")
    part_of_label = np.array([model.part_of_link[name] for name in observation.link_names], dtype=np.int64)
    if not len(observation.points):
        raise ObservationError("points: expected at least one observed point")
    part_index = part_of_label[observation.labels]
    return [observation.points[part_index == p.index] for p in model.parts]


def feature_matches(source_features: np.ndarray, target_features: np.ndarray,
                    mutual_only: bool = False) -> np.ndarray:
    """Correspondences (K, 2) [source index, target index] by nearest FPFH in both directions
    (their union; only the mutual ones when ``mutual_only``)."""
    if len(source_features) == 0 or len(target_features) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    s2t = cKDTree(target_features).query(source_features)[1]
    t2s = cKDTree(source_features).query(target_features)[1]
    forward = np.stack([np.arange(len(source_features)), s2t], axis=1)
    mutual = forward[t2s[s2t] == np.arange(len(source_features))]
    if mutual_only:
        return mutual
    backward = np.stack([t2s, np.arange(len(target_features))], axis=1)
    return np.unique(np.concatenate([forward, backward]), axis=0)


def farthest_point_sampling(points: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Indices of ``k`` points spread by farthest-point sampling (seeded start); all when fewer."""
    n = len(points)
    if n <= k:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = rng.integers(n)
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid target_T_source of paired points (..., N, 3), batched over leading axes."""
    if weights is None:
        weights = np.ones(source.shape[:-1])
    w = weights[..., None] / np.maximum(weights.sum(-1), 1e-12)[..., None, None]
    cs = (w * source).sum(-2)
    ct = (w * target).sum(-2)
    h = np.einsum("...ni,...nj->...ij", w * (source - cs[..., None, :]), target - ct[..., None, :])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    fix = np.ones((*d.shape, 3))
    fix[..., 2] = d
    rotation = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    pose = np.broadcast_to(np.eye(4), (*rotation.shape[:-2], 4, 4)).copy()
    pose[..., :3, :3] = rotation
    pose[..., :3, 3] = ct - np.einsum("...ij,...j->...i", rotation, cs)
    return pose


def synthetic_observation(model: ArticulatedObject, q: np.ndarray, camera_T_base: np.ndarray,
                          n_points: int = 3000, noise_m: float = 0.0, seed: int = 0,
                          init_root_pose: np.ndarray | None = None) -> Observation:
    """A partial view without the renderer (tests, development): the surface sampled at ``q``,
    moved into the camera frame, points hidden from the camera origin removed (Open3D hidden
    point removal), Gaussian noise of ``noise_m`` metres; each point labelled with its part's
    frame link."""
    points_base, part_index = model.sample_surface(n_points, seed, q)
    points_camera = points_base @ camera_T_base[:3, :3].T + camera_T_base[:3, 3]
    pcd = _to_o3d(points_camera)
    radius = 100.0 * float(np.linalg.norm(points_camera, axis=1).max())
    _, visible = pcd.hidden_point_removal(np.zeros(3), radius)
    visible = np.sort(np.asarray(visible, dtype=np.int64))
    rng = np.random.default_rng(seed + 1)
    points = points_camera[visible] + rng.normal(scale=noise_m, size=(len(visible), 3))
    link_names = [p.frame_link for p in model.parts]
    return Observation(points, part_index[visible], link_names, init_root_pose)


@dataclass
class RansacFit:
    """A rigid target_T_source from correspondences: inliers (bool per correspondence, distance
    below the threshold), hypotheses drawn."""

    target_T_source: np.ndarray
    inliers: np.ndarray
    hypotheses: int

    @property
    def inlier_fraction(self) -> float:
        return float(self.inliers.mean()) if len(self.inliers) else 0.0


def ransac_rigid(source: np.ndarray, target: np.ndarray, threshold: float, seed: int = 0,
                 max_hypotheses: int = 20000, confidence: float = 0.999, edge_ratio: float = 0.9,
                 chunk: int = 1000) -> RansacFit | None:
    """Seeded RANSAC over paired points (K, 3) -> (K, 3): triples drawn in vectorised chunks,
    pruned by edge-length similarity, solved by batched Kabsch, scored by inlier count, stopped
    once ``confidence`` is reached; the winner is refitted on its inliers. None when fewer than 3
    pairs or no triple passes. (Open3D's correspondence RANSAC is not reproducible across runs
    with its seed under OpenMP; this one gives the same pose for the same seed.)"""
    k = len(source)
    if k < 3:
        return None
    rng = np.random.default_rng(seed)
    best_count, best_pose, drawn = -1, None, 0
    needed = max_hypotheses
    while drawn < min(needed, max_hypotheses):
        n = min(chunk, max_hypotheses - drawn)
        triples = np.stack([rng.integers(0, k, n) for _ in range(3)], axis=1)
        drawn += n
        distinct = (triples[:, 0] != triples[:, 1]) & (triples[:, 1] != triples[:, 2]) & (triples[:, 0] != triples[:, 2])
        triples = triples[distinct]
        s, t = source[triples], target[triples]
        es = np.linalg.norm(s - np.roll(s, 1, axis=1), axis=-1)
        et = np.linalg.norm(t - np.roll(t, 1, axis=1), axis=-1)
        similar = np.all((es >= edge_ratio * et) & (et >= edge_ratio * es) & (es > 1e-9), axis=1)
        if not similar.any():
            continue
        poses = kabsch(s[similar], t[similar])
        moved = np.einsum("hij,kj->hki", poses[:, :3, :3], source) + poses[:, None, :3, 3]
        counts = (np.linalg.norm(moved - target[None], axis=-1) < threshold).sum(axis=1)
        h = int(np.argmax(counts))
        if counts[h] > best_count:
            best_count, best_pose = int(counts[h]), poses[h]
            w = best_count / k
            needed = int(np.ceil(np.log(1 - confidence) / np.log(max(1 - w ** 3, 1e-12)))) if w < 1 else 0
    if best_pose is None:
        return None
    pose = best_pose
    for _ in range(2):  # refit on the inliers
        inliers = np.linalg.norm(source @ pose[:3, :3].T + pose[:3, 3] - target, axis=1) < threshold
        if inliers.sum() < 3:
            break
        pose = kabsch(source[inliers], target[inliers])
    inliers = np.linalg.norm(source @ pose[:3, :3].T + pose[:3, 3] - target, axis=1) < threshold
    return RansacFit(pose, inliers, drawn)
