"""Where the keypoint row's restarts begin (camera_T_root of the root part): the global mode's
fixed rotation set and keypoint-RANSAC rotations, each placed behind the observed root points, or
turns of the refine mode's init; the batched rigid screening of the starts by point-to-plane ICP
of the root part; and the choice of the best distinct poses among many (metres, radians)."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from artpose.geometry import NearestNeighbours, make_pose, rotation_error_deg
from artpose.model import ArticulatedObject
from baselines.batched_icp import point_to_plane_steps
from baselines.dense_features import kabsch

if TYPE_CHECKING:
    from baselines.keypoint import KeypointConfig

__all__ = ["cube_rotations", "distinct_best", "placed_behind", "ransac_rotations", "rigid_screen", "root_starts",
           "start_rotations"]


def distinct_best(costs: np.ndarray, poses: np.ndarray, keep: int, scale: float,
                  min_angle_deg: float = 15.0, min_shift: float = 0.05) -> np.ndarray:
    """Indices of the ``keep`` lowest costs among poses (B, 4, 4) that differ from every better
    one kept by ``min_angle_deg`` or ``min_shift`` x scale (many starts end in the same place;
    keeping copies would crowd out the other basins)."""
    order = np.argsort(costs, kind="stable")
    rotations, translations = poses[order, None, :3, :3], poses[order, :3, 3]
    apart = (rotation_error_deg(rotations, np.swapaxes(rotations, 0, 1)) > min_angle_deg) | \
        (np.linalg.norm(translations[:, None] - translations[None], axis=-1) > min_shift * scale)  # (B, B)
    chosen: list[int] = []
    for i in range(len(order)):
        if apart[i, chosen].all():
            chosen.append(i)
        if len(chosen) == keep:
            break
    return order[np.array(chosen, dtype=np.int64)]


def start_rotations(seed: int = 0) -> np.ndarray:
    """Root rotations for global mode (144): the cube's 24 and the icosahedron's 60 twice (as is
    and turned by one seeded random rotation), so that every rotation lies within 41 degrees (median
    26) of some start."""
    icosahedral = Rotation.create_group("I").as_matrix()
    turn = Rotation.random(random_state=seed).as_matrix()
    return np.concatenate([cube_rotations(), icosahedral, turn @ icosahedral])


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations mapping the cube onto itself (3, 3) each."""
    mats = []
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (1, 0, 2), (0, 2, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            m = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs)):
                m[row, col] = 1.0 if s == 0 else -1.0
            if np.linalg.det(m) > 0:
                mats.append(m)
    return np.stack(mats)


def root_starts(model: ArticulatedObject, problem: dict, init: np.ndarray | None,
                cfg: KeypointConfig) -> tuple[np.ndarray, np.ndarray]:
    """Root rotations (B, 3, 3) and translations (B, 3) to start from."""
    root_observed = problem["obs"][problem["obs_part"] == 0]
    obs_centroid = (root_observed if len(root_observed) else problem["obs"]).mean(axis=0)
    root_vertices = model.parts[0].mesh.vertices
    base_points = root_vertices if len(root_vertices) else np.concatenate(
        [m.vertices for m in model.part_mesh_in_base() if not m.is_empty])
    model_centroid = 0.5 * (base_points.min(0) + base_points.max(0))
    if init is not None:
        turns = [np.eye(3)] + [Rotation.from_rotvec(np.radians(25.0) * s * np.eye(3)[a]).as_matrix()
                               for a in range(3) for s in (1.0, -1.0)]
        rotations = np.stack([t @ init[:3, :3] for t in turns])
        translations = np.stack([init[:3, 3] + init[:3, :3] @ model_centroid - r @ model_centroid for r in rotations])
        return rotations, translations
    rotations = list(start_rotations(cfg.seed))
    rotations += ransac_rotations(problem, model, cfg)
    rotations = np.stack(rotations)
    return rotations, placed_behind(rotations, obs_centroid, base_points, model_centroid)


def placed_behind(rotations: np.ndarray, obs_centroid: np.ndarray, model_points: np.ndarray,
                  model_centre: np.ndarray, fraction: float = 0.2) -> np.ndarray:
    """Translations (B, 3) of camera_T_model for rotations (B, 3, 3) that put ``model_centre``
    (model frame) ``fraction`` of the model's depth along the viewing ray (the extent of
    ``model_points``, model frame, turned by each rotation) behind ``obs_centroid`` (camera frame):
    observed points lie on a model's near side (0.2 lands closest to the true root on the
    built-in split)."""
    ray = obs_centroid / max(np.linalg.norm(obs_centroid), 1e-12)
    depth = np.einsum("bij,nj,i->bn", rotations, model_points - model_centre, ray)
    behind = fraction * (depth.max(axis=1) - depth.min(axis=1))
    return obs_centroid[None] + behind[:, None] * ray - rotations @ model_centre


def ransac_rotations(problem: dict, model: ArticulatedObject, cfg: KeypointConfig) -> list[np.ndarray]:
    """Root rotations of the best keypoint-match triples (seeded, batched Kabsch) of the part
    with the most matches, carried to the root at the zero configuration."""
    if cfg.ransac_hypotheses <= 0 or not len(problem["kp_part"]):
        return []
    counts = np.bincount(problem["kp_part"], minlength=len(model.parts))
    part = int(np.argmax(counts))
    sel = problem["kp_part"] == part
    src, dst = problem["kp_model"][sel], problem["kp_obs"][sel]
    if len(src) < 3:
        return []
    rng = np.random.default_rng(cfg.seed)
    triples = np.stack([rng.choice(len(src), 3, replace=False) for _ in range(500)])
    poses = kabsch(src[triples], dst[triples])  # (H, 4, 4) camera_T_part
    moved = np.einsum("hij,nj->hni", poses[:, :3, :3], src) + poses[:, None, :3, 3]
    inliers = (np.linalg.norm(moved - dst[None], axis=-1) < 2 * cfg.robust_scale * model.diagonal).sum(-1)
    order = np.argsort(-inliers, kind="stable")[: cfg.ransac_hypotheses]
    part_T_base = np.linalg.inv(model.part_poses(np.array([float(j.clip(0.0)) for j in model.movable_joints]))[part])
    return [(poses[h] @ part_T_base)[:3, :3] for h in order]


def rigid_screen(model: ArticulatedObject, problem: dict, rotations: np.ndarray, translations: np.ndarray,
                 iterations: int, cfg: KeypointConfig) -> tuple[np.ndarray, np.ndarray]:
    """A few Cauchy-weighted point-to-plane ICP steps (Gauss-Newton) of the root part's observed
    points for every start at once (batched nearest neighbours and 6x6 solves); returns the
    moved starts."""
    root_points = problem["obs"][problem["obs_part"] == 0]
    if len(root_points) < 3 or not len(problem["samples"][0]):
        return rotations, translations
    rng = np.random.default_rng(cfg.seed)
    n_screen = max(cfg.chamfer_points // 2, 10)
    if len(root_points) > n_screen:
        root_points = root_points[rng.choice(len(root_points), n_screen, replace=False)]
    tree = NearestNeighbours(problem["samples"][0])
    poses = point_to_plane_steps(make_pose(rotations, translations), root_points, tree, problem["normals"][0],
                                 cfg.robust_scale * model.diagonal, iterations)
    return poses[:, :3, :3], poses[:, :3, 3]
