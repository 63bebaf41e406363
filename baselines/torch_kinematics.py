"""Differentiable forward kinematics in torch (float64): rotation vectors to matrices and an
ArticulatedObject's part poses in the camera frame, batched over restarts."""
from __future__ import annotations

import numpy as np
import torch

from artpose.model import ArticulatedObject, JointType
from baselines.kinematic_fit import joint_offset

__all__ = ["DTYPE", "TorchKinematics", "rotvec_to_matrix_torch"]

DTYPE = torch.float64


def rotvec_to_matrix_torch(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula for rotation vectors (..., 3) -> (..., 3, 3), smooth at zero."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    theta = torch.sqrt(theta2 + 1e-24)
    small = theta2 < 1e-8
    # sin(t)/t and (1 - cos t)/t^2 with their Taylor series near zero
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / torch.where(small, 1.0, theta2))
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * k + b * (k @ k)


class TorchKinematics:
    """Forward kinematics of one ArticulatedObject in torch: camera_T_root (B, 4, 4) and joint
    states q (B, J) -> camera_T_part (B, P, 4, 4), differentiable in both."""

    def __init__(self, model: ArticulatedObject):
        self.model = model
        self.parents: list[int | None] = []
        self.offsets: list[torch.Tensor | None] = []
        self.joints: list[tuple[int, str, torch.Tensor] | None] = []
        for part in model.parts:
            if part.joint is None:
                self.parents.append(None)
                self.offsets.append(None)
                self.joints.append(None)
                continue
            joint = model.joints[part.joint]
            self.parents.append(model.parent_part(part))
            self.offsets.append(torch.as_tensor(joint_offset(model, joint), dtype=DTYPE))
            kind = "angular" if joint.is_angular else "prismatic" if joint.type is JointType.PRISMATIC else "fixed"
            self.joints.append((model.joint_index[joint.name], kind, torch.as_tensor(joint.axis, dtype=DTYPE)))
        self.frame_T_link = torch.as_tensor(np.stack([model.frame_T_link[n] for n in model.link_names]), dtype=DTYPE)
        self.part_of_link = [model.part_of_link[n] for n in model.link_names]

    def _motion(self, kind: str, axis: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """joint_T_child (B, 4, 4) for states q (B,)."""
        motion = torch.eye(4, dtype=q.dtype).repeat(len(q), 1, 1)
        if kind == "angular":
            motion[:, :3, :3] = rotvec_to_matrix_torch(q[:, None] * axis)
        elif kind == "prismatic":
            motion[:, :3, 3] = q[:, None] * axis
        return motion

    def part_poses(self, camera_T_root: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        poses: list[torch.Tensor] = []
        for parent, offset, joint in zip(self.parents, self.offsets, self.joints):
            if parent is None:
                poses.append(camera_T_root)
                continue
            index, kind, axis = joint
            poses.append(poses[parent] @ offset @ self._motion(kind, axis, q[:, index]))
        return torch.stack(poses, dim=1)

    def link_poses(self, camera_T_root: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """camera_T_link (B, L, 4, 4) in model.link_names order."""
        return self.part_poses(camera_T_root, q)[:, self.part_of_link] @ self.frame_T_link
