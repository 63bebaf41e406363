"""Partial observations of an articulated object: a pinhole camera, ray casting, sensor noise.

A :class:`Camera` (OpenCV convention: x right, y down, z forward) looks at the object from a
viewpoint drawn by :func:`sample_viewpoint`. A :class:`RaycastScene` holds every link mesh posed at
one joint state in one Open3D ``RaycastingScene`` (one geometry per link, so the geometry id of a
hit is its link label); it is built once per (model, q) and cast from any number of viewpoints.
:func:`render` turns the first hits into an :class:`~artpose.observation.Observation` (camera-frame
points, per-point link labels) and its :class:`~artpose.observation.GroundTruth`, with depth noise
along the ray, optional outliers, label flips near part boundaries and a seeded cap on the count.
Self-occlusion is real: only the first surface along each pixel's ray is seen.
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from artpose.errors import ConfigError, ObservationError
from artpose.geometry import invert_pose, make_pose, transform_points
from artpose.model import ArticulatedObject
from artpose.observation import GroundTruth, Observation

__all__ = ["Camera", "RenderNoise", "RaycastScene", "Hits", "RenderedObservation", "look_at",
           "sample_viewpoint", "viewpoint_pose", "render"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels; an image of ``width`` x ``height`` pixels.

    Pixel (u, v) looks along the camera-frame direction ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1).
    The default (fx = fy = 300 px) sees about 56 x 44 degrees.
    """

    width: int = 320
    height: int = 240
    fx: float = 300.0
    fy: float = 300.0
    cx: float = 160.0
    cy: float = 120.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"camera: expected positive width, height, fx, fy, got {self}")

    @property
    def intrinsic_matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def pixel_directions(self) -> np.ndarray:
        """(H, W, 3) camera-frame ray directions with z = 1, so a hit at ray length t has depth t
        (computed once per intrinsics; read-only)."""
        return _pixel_directions(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def to_json(self) -> dict[str, float]:
        return asdict(self)


@lru_cache(maxsize=8)
def _pixel_directions(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    directions = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).astype(np.float32)
    directions.flags.writeable = False
    return directions


@dataclass(frozen=True)
class RenderNoise:
    """Sensor imperfections. ``depth_sigma_diag``: std of noise along the ray, as a fraction of the
    object's diagonal (so metric and unit-size objects get the same relative noise);
    ``outlier_fraction``: share of the output points replaced by points uniform in the object's
    bounding box grown by ``outlier_margin`` (fraction of the diagonal on each side), labelled like
    their nearest surface point; ``label_flip_near_boundary``: probability that a point near a part
    boundary takes the other part's link label, where near means that a pixel within
    ``boundary_radius_px`` pixels (Chebyshev distance) shows another part, as a 2D segmentation
    network would blur the boundary.

    ``depth_sigma_m`` and ``depth_sigma_z2``: a metric sensor model beside the relative one, a std of
    ``depth_sigma_m + depth_sigma_z2 * z**2`` metres at depth z (metres), as depth cameras' noise grows
    with the square of the distance: a small object seen close gets little noise, a large one far
    off much more, where ``depth_sigma_diag`` gives every size the same relative noise. The stds add.
    Off (0) by default and in the built-in benchmark."""

    depth_sigma_diag: float = 0.0
    outlier_fraction: float = 0.0
    outlier_margin: float = 0.1
    label_flip_near_boundary: float = 0.0
    boundary_radius_px: int = 2
    depth_sigma_m: float = 0.0
    depth_sigma_z2: float = 0.0

    def __post_init__(self) -> None:
        if self.depth_sigma_diag < 0 or not 0 <= self.outlier_fraction < 1 or self.outlier_margin < 0:
            raise ConfigError(f"noise: expected depth_sigma_diag >= 0, 0 <= outlier_fraction < 1, got {self}")
        if not (np.isfinite(self.depth_sigma_m) and np.isfinite(self.depth_sigma_z2)
                and self.depth_sigma_m >= 0 and self.depth_sigma_z2 >= 0):
            raise ConfigError(f"noise: expected finite depth_sigma_m >= 0 and depth_sigma_z2 >= 0, got {self}")
        if not 0 <= self.label_flip_near_boundary <= 1 or self.boundary_radius_px < 1:
            raise ConfigError(f"noise: expected 0 <= label_flip_near_boundary <= 1 and boundary_radius_px >= 1, got {self}")

    @staticmethod
    def none() -> "RenderNoise":
        return RenderNoise()

    @staticmethod
    def default() -> "RenderNoise":
        """Moderate noise used for the built-in benchmark."""
        return RenderNoise(depth_sigma_diag=0.002, outlier_fraction=0.01, label_flip_near_boundary=0.2)

    @property
    def metric(self) -> bool:
        return self.depth_sigma_m > 0 or self.depth_sigma_z2 > 0

    def to_json(self) -> dict[str, float]:
        """The fields; the metric model's only when it is on, so folders made before it keep their settings."""
        data = asdict(self)
        if not self.metric:
            data.pop("depth_sigma_m"), data.pop("depth_sigma_z2")
        return data


def look_at(eye_base: np.ndarray, target_base: np.ndarray, up_base: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """camera_T_base of a camera at ``eye_base`` whose z axis points at ``target_base`` and whose
    y axis (image down) is as close to -up as possible."""
    eye_base, target_base, up_base = (np.asarray(a, dtype=float) for a in (eye_base, target_base, up_base))
    forward = target_base - eye_base
    if np.linalg.norm(forward) < 1e-12:
        raise ConfigError("look_at: expected the eye and the target at different places")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up_base)
    if np.linalg.norm(right) < 1e-9:  # looking straight along up: any right vector will do
        right = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    base_T_camera = make_pose(np.stack([right, down, forward], axis=1), eye_base)
    return invert_pose(base_T_camera)


def sample_viewpoint(
    rng: np.random.Generator,
    centre_base: np.ndarray,
    diagonal: float,
    distance_range: tuple[float, float] = (1.5, 2.5),
    elevation_range: tuple[float, float] = (10.0, 60.0),
    azimuth_range: tuple[float, float] = (0.0, 360.0),
    up_base: np.ndarray = (0.0, 0.0, 1.0),
) -> tuple[np.ndarray, dict[str, float]]:
    """camera_T_base looking at ``centre_base`` from a distance uniform in ``distance_range`` (in
    object diagonals), an elevation above the plane normal to ``up_base`` and an azimuth about it
    (degrees, uniform in their ranges). Returns the pose and the drawn values (metres, degrees)."""
    for name, (lo, hi) in (("distance_range", distance_range), ("elevation_range", elevation_range),
                           ("azimuth_range", azimuth_range)):
        if lo > hi:
            raise ConfigError(f"{name}: expected (low, high) with low <= high, got {(lo, hi)}")
    if distance_range[0] <= 0 or diagonal <= 0:
        raise ConfigError(f"distance_range, diagonal: expected positive values, got {distance_range}, {diagonal}")
    distance = rng.uniform(*distance_range) * diagonal
    elevation = rng.uniform(*elevation_range)
    azimuth = rng.uniform(*azimuth_range)
    return viewpoint_pose(centre_base, distance, elevation, azimuth, up_base)


def viewpoint_pose(centre_base: np.ndarray, distance_m: float, elevation_deg: float, azimuth_deg: float,
                   up_base: np.ndarray = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, dict[str, float]]:
    """camera_T_base looking at ``centre_base`` (base frame, metres) from ``distance_m`` metres, at
    ``elevation_deg`` above the plane normal to ``up_base`` and ``azimuth_deg`` about it (degrees),
    with the values as a dict (metres, degrees)."""
    distance = float(distance_m)
    elevation, azimuth = np.radians(elevation_deg), np.radians(azimuth_deg)
    up = np.asarray(up_base, dtype=float) / np.linalg.norm(up_base)
    # an orthonormal ground plane (e1, e2) normal to up; for up = +z it is (x, y)
    e1 = np.cross([0.0, 1.0, 0.0], up) if abs(up[1]) < 0.9 else np.cross(up, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    direction = np.cos(elevation) * (np.cos(azimuth) * e1 + np.sin(azimuth) * e2) + np.sin(elevation) * up
    eye = np.asarray(centre_base, dtype=float) + distance * direction
    values = {"distance_m": float(distance), "elevation_deg": float(np.degrees(elevation)),
              "azimuth_deg": float(np.degrees(azimuth))}
    return look_at(eye, centre_base, up), values


@dataclass
class Hits:
    """First hits of one cast: camera-frame points (N, 3) metres, link index (into
    model.link_names) per point, and the flat pixel index (v * width + u) per point."""

    points_camera: np.ndarray
    link_index: np.ndarray
    pixel_index: np.ndarray

    def depth_image(self, camera: Camera) -> np.ndarray:
        """(H, W) float32 depth (metres along z), 0 where nothing was hit."""
        depth = np.zeros(camera.height * camera.width, dtype=np.float32)
        depth[self.pixel_index] = self.points_camera[:, 2]
        return depth.reshape(camera.height, camera.width)


class RaycastScene:
    """Every link mesh of ``model`` posed at joint state ``q`` in one Open3D RaycastingScene.

    Built once per configuration (BVH included, so casts pay only for the rays); ``cast`` renders
    any viewpoint. Only pixels inside the projection of the object's bounding box are cast: the
    others cannot hit anything.
    """

    def __init__(self, model: ArticulatedObject, q: np.ndarray | None = None):
        import open3d as o3d

        self.model = model
        self.q = model.configuration(q)
        self.base_T_link = model.forward_kinematics(self.q)
        self.scene = o3d.t.geometry.RaycastingScene()
        geometry_link = []
        corners = []
        for link_index, name in enumerate(model.link_names):
            mesh = model.links[name].mesh
            if mesh.is_empty:
                continue
            vertices_base = transform_points(self.base_T_link[name], mesh.vertices).astype(np.float32)
            geometry_id = self.scene.add_triangles(
                o3d.core.Tensor(vertices_base), o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32))
            )
            if geometry_id != len(geometry_link):
                raise RuntimeError("open3d: expected consecutive geometry ids")
            geometry_link.append(link_index)
            corners.append(vertices_base.min(0))
            corners.append(vertices_base.max(0))
        if not geometry_link:
            raise ObservationError(f"{model.name}: expected at least one link with a mesh to render")
        # one entry more: Open3D's INVALID_ID (2**32 - 1) is mapped to -1 through the modulo below
        self.geometry_link = np.asarray(geometry_link + [-1], dtype=np.int64)
        corners = np.asarray(corners)
        self.bbox_min_base, self.bbox_max_base = corners.min(0), corners.max(0)
        self.centre_base = 0.5 * (self.bbox_min_base + self.bbox_max_base)
        self.diagonal = float(np.linalg.norm(self.bbox_max_base - self.bbox_min_base))
        # build the BVH now, so the first cast costs what every cast costs
        self.scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], dtype=np.float32)))

    def bbox_corners_base(self, margin: float = 0.0) -> np.ndarray:
        lo, hi = self.bbox_min_base - margin, self.bbox_max_base + margin
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def pixel_window(self, camera_T_base: np.ndarray, camera: Camera) -> tuple[int, int, int, int]:
        """(u0, u1, v0, v1): the image rectangle that can see the object (whole image when a box
        corner lies behind the camera)."""
        corners_camera = transform_points(camera_T_base, self.bbox_corners_base())
        if np.any(corners_camera[:, 2] <= 1e-9):
            return 0, camera.width, 0, camera.height
        u = camera.fx * corners_camera[:, 0] / corners_camera[:, 2] + camera.cx
        v = camera.fy * corners_camera[:, 1] / corners_camera[:, 2] + camera.cy
        u0 = int(np.clip(np.floor(u.min()) - 1, 0, camera.width))
        u1 = int(np.clip(np.ceil(u.max()) + 1, 0, camera.width))
        v0 = int(np.clip(np.floor(v.min()) - 1, 0, camera.height))
        v1 = int(np.clip(np.ceil(v.max()) + 1, 0, camera.height))
        return u0, u1, v0, v1

    def cast(self, camera_T_base: np.ndarray, camera: Camera = Camera(), nthreads: int = 0) -> Hits:
        """First hits of every pixel ray of ``camera`` at ``camera_T_base`` (one cast_rays call)."""
        import open3d as o3d

        u0, u1, v0, v1 = self.pixel_window(camera_T_base, camera)
        if u0 >= u1 or v0 >= v1:
            return Hits(np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
        directions_camera = camera.pixel_directions()[v0:v1, u0:u1].reshape(-1, 3)
        base_T_camera = invert_pose(camera_T_base)
        rays = np.empty((len(directions_camera), 6), dtype=np.float32)
        rays[:, :3] = base_T_camera[:3, 3]
        rays[:, 3:] = directions_camera @ base_T_camera[:3, :3].T.astype(np.float32)
        result = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)
        t_hit = result["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        geometry = result["geometry_ids"].numpy()[hit].astype(np.int64)
        # directions have z = 1 in the camera frame, so t is the depth and the point is t * d
        points_camera = directions_camera[hit].astype(np.float64) * t_hit[hit, None]
        rows, cols = np.divmod(np.flatnonzero(hit), u1 - u0)
        pixel_index = (rows + v0) * camera.width + cols + u0
        link_index = self.geometry_link[np.minimum(geometry, len(self.geometry_link) - 1)]
        return Hits(points_camera, link_index, pixel_index)

    def __repr__(self) -> str:
        return f"RaycastScene({self.model.name!r}, links={len(self.geometry_link) - 1}, diagonal={self.diagonal:.3f} m)"


@dataclass
class RenderedObservation:
    """An observation, its ground truth and (when asked for) the noiseless depth image (H, W)."""

    observation: Observation
    ground_truth: GroundTruth
    depth: np.ndarray | None = None
    hits: Hits | None = field(default=None, repr=False)


@lru_cache(maxsize=8)
def _window_offsets(radius: int) -> np.ndarray:
    """(K, 2) pixel offsets (dv, du) within ``radius`` (Chebyshev), nearest first, (0, 0) left out."""
    offsets = np.array([(dv, du) for dv in range(-radius, radius + 1) for du in range(-radius, radius + 1)
                        if (dv, du) != (0, 0)])
    return offsets[np.argsort(np.hypot(offsets[:, 0], offsets[:, 1]), kind="stable")]


def _flip_boundary_labels(hits: Hits, keep: np.ndarray, part_of_link: np.ndarray, camera: Camera,
                          noise: RenderNoise, rng: np.random.Generator) -> np.ndarray:
    """Link labels of the kept hits where, with probability p, a point with another part's pixel
    nearby takes the link label of the nearest such pixel."""
    links = hits.link_index[keep]
    hit_parts = part_of_link[hits.link_index]
    if noise.label_flip_near_boundary <= 0 or hit_parts.min() == hit_parts.max():
        return links
    r = noise.boundary_radius_px
    # padded images of the part and link hit at every pixel (-1: nothing)
    part_image = np.full((camera.height + 2 * r, camera.width + 2 * r), -1, dtype=np.int64)
    link_image = part_image.copy()
    rows, cols = np.divmod(hits.pixel_index, camera.width)
    part_image[rows + r, cols + r] = hit_parts
    link_image[rows + r, cols + r] = hits.link_index
    offsets = _window_offsets(r)
    nv = rows[keep, None] + r + offsets[None, :, 0]  # (N, K)
    nu = cols[keep, None] + r + offsets[None, :, 1]
    neighbour_part = part_image[nv, nu]
    other = (neighbour_part >= 0) & (neighbour_part != part_of_link[links][:, None])
    flip = other.any(axis=1) & (rng.random(len(links)) < noise.label_flip_near_boundary)
    nearest = np.argmax(other, axis=1)
    out = links.copy()
    out[flip] = link_image[nv[flip, nearest[flip]], nu[flip, nearest[flip]]]
    return out


def _with_depth_noise(points: np.ndarray, noise: RenderNoise, diagonal: float,
                      rng: np.random.Generator) -> np.ndarray:
    """Camera-frame ``points`` moved by depth noise along each pixel's ray (scaling a point scales
    its depth); the points themselves when the noise has no depth term."""
    if noise.depth_sigma_diag > 0 or noise.metric:
        sigma = noise.depth_sigma_diag * diagonal
        if noise.metric:
            sigma = sigma + noise.depth_sigma_m + noise.depth_sigma_z2 * points[:, 2] ** 2
        depth_noise = rng.normal(0.0, sigma, size=len(points))
        # a point never crosses half way to the camera (a large metric std could put it behind it;
        # at the built-in benchmark's noise this would take a 375-sigma draw)
        depth_noise = np.maximum(depth_noise, -0.5 * points[:, 2])
        points = points * (1.0 + depth_noise / points[:, 2])[:, None]
    return points


def _with_outliers(points: np.ndarray, labels: np.ndarray, n_outliers: int, scene: RaycastScene,
                   camera_T_base: np.ndarray, noise: RenderNoise,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``points`` and ``labels`` followed by ``n_outliers`` points uniform in the object's box grown
    by ``noise.outlier_margin`` diagonals, each labelled like its nearest surface point."""
    margin = noise.outlier_margin * scene.diagonal
    lo, hi = scene.bbox_min_base - margin, scene.bbox_max_base + margin
    outliers_camera = transform_points(camera_T_base, rng.uniform(lo, hi, size=(n_outliers, 3)))
    nearest = cKDTree(points, balanced_tree=False, compact_nodes=False).query(outliers_camera)[1]
    return np.concatenate([points, outliers_camera]), np.concatenate([labels, labels[nearest]])


def render(
    model: ArticulatedObject,
    q: np.ndarray | None,
    camera_T_base: np.ndarray,
    camera: Camera = Camera(),
    rng: np.random.Generator | int = 0,
    noise: RenderNoise = RenderNoise(),
    max_points: int = 2048,
    scene: RaycastScene | None = None,
    return_depth: bool = False,
    meta: dict[str, Any] | None = None,
) -> RenderedObservation:
    """A partial observation of ``model`` at joint state ``q`` seen from ``camera_T_base``.

    ``scene`` (a RaycastScene of the same model and q) is reused when given. ``rng`` (a Generator
    or a seed) drives subsampling and noise: the same seed gives the same observation. Points are in
    the camera frame (metres), labels index ``model.link_names``. The ground truth holds
    camera_T_link of every link, every joint state and, in ``meta``, the camera intrinsics, the
    visible point count per link (before label noise) and the pixels hit per link.
    """
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    if max_points < 1:
        raise ConfigError(f"max_points: expected at least 1, got {max_points}")
    q = model.configuration(q)
    if scene is None:
        scene = RaycastScene(model, q)
    elif scene.model is not model or not np.allclose(scene.q, q):
        raise ConfigError("scene: expected a RaycastScene built from the same model and joint state")
    camera_T_base = np.asarray(camera_T_base, dtype=float)
    hits = scene.cast(camera_T_base, camera)
    if len(hits.points_camera) == 0:
        raise ObservationError(f"{model.name}: expected the object in view of the camera, no ray hit it")

    # cap the count by seeded subsampling; outliers take their share of the cap, leaving at least
    # one surface point (their labels come from it), so the total never exceeds the cap
    n_total = min(len(hits.points_camera), max_points)
    n_outliers = min(int(round(noise.outlier_fraction * n_total)), n_total - 1)
    n_surface = n_total - n_outliers
    keep = np.sort(rng.choice(len(hits.points_camera), size=n_surface, replace=False))
    points = hits.points_camera[keep]
    true_links = hits.link_index[keep]

    points = _with_depth_noise(points, noise, scene.diagonal, rng)
    part_of_link = np.array([model.part_of_link[n] for n in model.link_names])
    labels = _flip_boundary_labels(hits, keep, part_of_link, camera, noise, rng)
    if n_outliers > 0:
        points, labels = _with_outliers(points, labels, n_outliers, scene, camera_T_base, noise, rng)

    camera_T_link = {name: camera_T_base @ base_T for name, base_T in scene.base_T_link.items()}
    visible = np.bincount(true_links, minlength=len(model.link_names))
    pixels = np.bincount(hits.link_index, minlength=len(model.link_names))
    info = {
        "camera": camera.to_json(),
        "camera_T_base": camera_T_base.tolist(),
        "noise": noise.to_json(),
        "max_points": int(max_points),
        "visible_points": {n: int(c) for n, c in zip(model.link_names, visible)},
        "visible_pixels": {n: int(c) for n, c in zip(model.link_names, pixels)},
        "outliers": int(n_outliers),
        "labels_flipped": int(np.sum(labels[: len(true_links)] != true_links)),
        "diagonal_m": scene.diagonal,
    }
    info.update(meta or {})
    observation = Observation(points, labels, list(model.link_names))
    ground_truth = GroundTruth(camera_T_link, model.joint_dict(q), info)
    return RenderedObservation(observation, ground_truth, hits.depth_image(camera) if return_depth else None, hits)
