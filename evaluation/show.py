"""Pictures of single estimates: the observed points with the model posed by an estimate laid over
them, a colour per part, from two viewpoints (the camera's, and from above).

The estimate is an :class:`~artpose.pipeline.Estimate`, an OUT.json of the estimate contract, or
None: then the ground truth beside the observation is drawn when it exists, else the model at the
observation's initial root pose with zero joint states.
"""
from __future__ import annotations

import io
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from artpose.errors import ArtposeError, ObservationError
from artpose.geometry import transform_points
from artpose.model import ArticulatedObject
from artpose.observation import GroundTruth, Observation, atomic_write_bytes

__all__ = ["posed_model_points", "render_estimate", "load_estimate_json"]

log = logging.getLogger(__name__)


def load_estimate_json(path: str | Path) -> dict[str, Any]:
    """An OUT.json of the estimate contract, as ``{camera_T_link: {link: 4x4}, joints, method}``."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ObservationError(f"{path}: expected an estimate JSON with camera_T_link ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("camera_T_link"), dict):
        found = type(data.get("camera_T_link") if isinstance(data, dict) else data).__name__
        raise ObservationError(f"{path}: expected an estimate JSON object whose camera_T_link maps each link to "
                               f"a 4x4 pose, found {found}")
    poses = {}
    for link, value in data["camera_T_link"].items():
        try:
            pose = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            pose = None
        if pose is None or pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            found = ("no numeric array" if pose is None else
                     f"shape {pose.shape}" if pose.shape != (4, 4) else "NaN/inf entries")
            raise ObservationError(f"{path}: camera_T_link[{link!r}]: expected a finite 4x4 pose, found {found}")
        poses[str(link)] = pose
    joints = data.get("joints", {})
    if not isinstance(joints, dict):
        raise ObservationError(f"{path}: joints: expected a mapping of joint name to value, found {type(joints).__name__}")
    method = data.get("method", Path(path).stem)
    return {"method": str(method), "camera_T_link": poses, "joints": dict(joints)}


def posed_model_points(model: ArticulatedObject, camera_T_link: dict[str, np.ndarray], n_per_part: int = 400,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Model surface points in the camera frame posed by ``camera_T_link``; (points, part index)."""
    points, labels = [], []
    for part, pts in zip(model.parts, model.sample_part_points(n_per_part, seed)):
        if len(pts) == 0 or part.frame_link not in camera_T_link:
            continue
        points.append(transform_points(np.asarray(camera_T_link[part.frame_link], dtype=float), pts))
        labels.append(np.full(len(pts), part.index))
    if not points:
        return np.zeros((0, 3)), np.zeros(0, dtype=int)
    return np.concatenate(points), np.concatenate(labels)


def _default_poses(model: ArticulatedObject, observation: Observation, observation_path: Path | None):
    if observation_path is not None:
        from artpose.observation import ground_truth_path

        gt_path = ground_truth_path(observation_path)
        if gt_path.is_file():
            return GroundTruth.load(gt_path).camera_T_link, "ground truth"
    if observation.init_root_pose is None:
        raise ArtposeError("show: expected an estimate JSON, a ground truth beside the observation, or an "
                           "init_root_pose in it; found none")
    base_T = model.forward_kinematics(None)
    return {n: observation.init_root_pose @ T for n, T in base_T.items()}, "initial root pose, zero joints"


def render_estimate(model: ArticulatedObject, observation: Observation, out_path: str | Path,
                    estimate: Any = None, title: str = "", observation_path: str | Path | None = None,
                    reference_T_link: dict[str, np.ndarray] | None = None) -> Path:
    """Write a PNG: observed points (black) and the posed model (a colour per part) from the
    camera's viewpoint and from above. ``reference_T_link`` (e.g. the truth) is drawn as grey
    outlines when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if estimate is None:
        camera_T_link, what = _default_poses(model, observation, Path(observation_path) if observation_path else None)
    else:
        camera_T_link = estimate.camera_T_link if hasattr(estimate, "camera_T_link") else estimate["camera_T_link"]
        what = getattr(estimate, "method", None) or (estimate.get("method") if isinstance(estimate, dict) else "")
    model_pts, part_idx = posed_model_points(model, camera_T_link)
    ref_pts = posed_model_points(model, reference_T_link, 250)[0] if reference_T_link is not None else None
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, 2, figsize=(10, 5), dpi=90)
    # camera view: x right, y down (image convention); top view: x right, z (depth) up
    for ax, (i, j, name, flip) in zip(axes, [(0, 1, "camera view (x, y)", True), (0, 2, "from above (x, z)", False)]):
        if ref_pts is not None and len(ref_pts):
            ax.scatter(ref_pts[:, i], ref_pts[:, j], s=2, c="0.8", label="truth")
        obs = observation.points
        ax.scatter(obs[:, i], obs[:, j], s=3, c="k", alpha=0.6, label="observed")
        for part in np.unique(part_idx):
            sel = part_idx == part
            ax.scatter(model_pts[sel, i], model_pts[sel, j], s=2, color=cmap(int(part) % 10), alpha=0.5,
                       label=f"part {int(part)} {model.parts[int(part)].frame_link}")
        ax.set_aspect("equal", adjustable="datalim")
        if flip:
            ax.invert_yaxis()
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=6, loc="best", markerscale=3)
    fig.suptitle(f"{title or model.name} — {what}", fontsize=10)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    atomic_write_bytes(out_path, buffer.getvalue())
    return Path(out_path)
