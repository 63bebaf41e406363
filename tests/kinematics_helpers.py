"""Synthetic observations for the kinematics / pipeline tests: model surface at a configuration,
back faces culled (points facing the camera kept), Gaussian noise, labels by part frame link."""
from __future__ import annotations

import numpy as np

from artpose.geometry import make_pose, perturb_pose, rotvec_to_matrix, transform_points
from artpose.observation import GroundTruth, Observation


def look_at_pose(distance: float, seed: int) -> np.ndarray:
    """camera_T_base: the object at ``distance`` in front of the camera (+z), randomly turned."""
    rng = np.random.default_rng(seed)
    rotation = rotvec_to_matrix(rng.normal(size=3) * 0.8)
    return make_pose(rotation, np.array([0.0, 0.0, distance]))


def synthetic_observation(model, q, seed=0, n_per_part=300, noise=0.002, camera_T_base=None,
                          drop_parts=(), init_error=(0.0, 0.0), keep_per_part=None):
    """(Observation, GroundTruth) of ``model`` at joint states ``q``; ``noise`` and ``init_error``
    (radians, fraction of the diagonal) scale with the object; parts in ``drop_parts`` (indices)
    get no points; ``keep_per_part`` {part: count} keeps at most that many of a part's points."""
    rng = np.random.default_rng(seed)
    diag = model.diagonal
    camera_T_base = look_at_pose(2.0 * diag, seed) if camera_T_base is None else camera_T_base
    base_T_part = model.part_poses(q)
    points, labels = [], []
    link_names = list(model.link_names)
    for p, part in enumerate(model.parts):
        if p in drop_parts:
            continue
        x, n = part.mesh.sample_with_normals(n_per_part, rng)
        if not len(x):
            continue
        camera_T_part = camera_T_base @ base_T_part[p]
        y = transform_points(camera_T_part, x)
        ny = n @ camera_T_part[:3, :3].T
        facing = np.einsum("ni,ni->n", ny, -y) > 0
        y = y[facing]
        if keep_per_part and p in keep_per_part:
            y = y[: keep_per_part[p]]
        points.append(y + rng.normal(scale=noise * diag, size=y.shape))
        labels.append(np.full(len(y), link_names.index(part.frame_link)))
    init = perturb_pose(camera_T_base, rng, init_error[0], init_error[1] * diag)
    obs = Observation(np.concatenate(points), np.concatenate(labels), link_names, init)
    base_T_link = model.forward_kinematics(q)
    gt = GroundTruth({k: camera_T_base @ v for k, v in base_T_link.items()}, model.joint_dict(q), {})
    return obs, gt


def visible_fraction(model, camera_T_root, q, parts, occluders, n_per_part=400, seed=0):
    """Fraction of the camera-facing surface samples of ``parts`` (indices) at ``(camera_T_root, q)``
    that no triangle of the ``occluders`` (part indices) hides: rays cast from the camera centre
    through trimesh, independent of the solvers' free-space test on observed points."""
    import trimesh

    rng = np.random.default_rng(seed)
    camera_T_part = [camera_T_root @ T for T in model.part_poses(q)]
    points, normals = [], []
    for p in parts:
        x, n = model.parts[p].mesh.sample_with_normals(n_per_part, rng)
        points.append(transform_points(camera_T_part[p], x))
        normals.append(n @ camera_T_part[p][:3, :3].T)
    y, ny = np.concatenate(points), np.concatenate(normals)
    y = y[np.einsum("ni,ni->n", ny, -y) > 0]
    ranges = np.linalg.norm(y, axis=1)
    occluder = trimesh.util.concatenate([
        trimesh.Trimesh(transform_points(camera_T_part[p], model.parts[p].mesh.vertices), model.parts[p].mesh.faces,
                        process=False) for p in occluders])
    hits, ray, _ = occluder.ray.intersects_location(np.zeros_like(y), y / ranges[:, None], multiple_hits=False)
    hidden = np.zeros(len(y), dtype=bool)
    hidden[ray[np.linalg.norm(hits, axis=1) < ranges[ray] - 1e-6]] = True
    return float(1.0 - hidden.mean())
