"""Forward kinematics of parts in the camera frame and the jacobians of moved model points.

A part's pose is ``camera_T_part = camera_T_root @ base_T_part(q)``; ``base_T_part`` multiplies, along
the part's chain of movable joints, the static ``parentframe_T_joint`` (fixed-joint offsets inside the
parent part included) and the joint motion. Jacobians are taken with GTSAM's conventions: the root is
perturbed on the right, ``camera_T_root @ Exp([omega, v])`` (tangent order rotation, translation);
a joint state is perturbed additively.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from artpose.geometry import invert_pose
from artpose.model import ArticulatedObject

__all__ = ["KinematicTree", "kinematic_tree", "skew"]


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


@dataclass(frozen=True)
class _PartJoint:
    parent_part: int
    joint_index: int            # index into model.movable_joints / q
    parent_T_joint: np.ndarray  # parent part frame -> joint frame (before the motion)
    axis: np.ndarray            # unit axis in the joint frame
    angular: bool
    axis_skew: np.ndarray       # [axis]x and its square, for Rodrigues' formula
    axis_skew2: np.ndarray


_TREES: "weakref.WeakKeyDictionary[ArticulatedObject, KinematicTree]" = weakref.WeakKeyDictionary()


def kinematic_tree(model: ArticulatedObject) -> "KinematicTree":
    """The KinematicTree of ``model``, made once per model object."""
    if model not in _TREES:
        _TREES[model] = KinematicTree(model)
    return _TREES[model]


class KinematicTree:
    """Part-level kinematic tree of an ArticulatedObject, for fast FK and point jacobians."""

    def __init__(self, model: ArticulatedObject):
        self.model = model
        self.num_parts = len(model.parts)
        self.num_joints = model.num_joints
        self.part_joint: list[_PartJoint | None] = [None]
        for part in model.parts[1:]:
            joint = model.joints[part.joint]
            self.part_joint.append(_PartJoint(
                parent_part=model.part_of_link[joint.parent],
                joint_index=model.joint_index[joint.name],
                parent_T_joint=model.frame_T_link[joint.parent] @ joint.parent_T_joint,
                axis=np.asarray(joint.axis, dtype=float),
                angular=joint.is_angular,
                axis_skew=skew(joint.axis),
                axis_skew2=skew(joint.axis) @ skew(joint.axis),
            ))
        # chain[p]: the parts whose joints move part p, root side first (p included, root excluded)
        self.chain: list[list[int]] = [[]]
        for p in range(1, self.num_parts):
            self.chain.append(self.chain[self.part_joint[p].parent_part] + [p])
        #: joint_part[j]: the part that joint j (index into q) moves
        self.joint_part = {self.part_joint[p].joint_index: p for p in range(1, self.num_parts)}
        self.children: list[list[int]] = [[] for _ in range(self.num_parts)]
        for p in range(1, self.num_parts):
            self.children[self.part_joint[p].parent_part].append(p)
        self._last_poses: tuple | None = None

    def chain_joints(self, part: int) -> list[int]:
        """Joint indices (into q) that move ``part``, root side first."""
        return [self.part_joint[c].joint_index for c in self.chain[part]]

    def subtree(self, part: int) -> list[int]:
        """``part`` and every part below it, parents first."""
        out = [part]
        for p in out:
            out.extend(self.children[p])
        return out

    def poses(self, camera_T_root: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """camera_T_part (P, 4, 4) and camera_T_joint (P, 4, 4) of every part (the joint frame before
        its motion; identity-free root entry equals the root pose). Read-only arrays: the last call's
        are kept and returned again for the same (camera_T_root, q) -- a factor graph evaluates every
        part's factor at the same values in turn."""
        camera_T_root = np.asarray(camera_T_root, dtype=float)
        key = (camera_T_root.tobytes(), np.asarray(q, dtype=float).tobytes())
        if self._last_poses is not None and self._last_poses[0] == key:
            return self._last_poses[1]
        camera_T_part = np.empty((self.num_parts, 4, 4))
        camera_T_joint = np.empty((self.num_parts, 4, 4))
        camera_T_part[0] = camera_T_joint[0] = camera_T_root
        for p in range(1, self.num_parts):
            pj = self.part_joint[p]
            camera_T_joint[p] = camera_T_part[pj.parent_part] @ pj.parent_T_joint
            qj = float(q[pj.joint_index])
            if pj.angular:
                rotation = np.eye(3) + np.sin(qj) * pj.axis_skew + (1.0 - np.cos(qj)) * pj.axis_skew2
                camera_T_part[p, :3, :3] = camera_T_joint[p, :3, :3] @ rotation
                camera_T_part[p, :3, 3] = camera_T_joint[p, :3, 3]
            else:
                camera_T_part[p, :3, :3] = camera_T_joint[p, :3, :3]
                camera_T_part[p, :3, 3] = camera_T_joint[p, :3, :3] @ (qj * pj.axis) + camera_T_joint[p, :3, 3]
            camera_T_part[p, 3] = (0.0, 0.0, 0.0, 1.0)
        camera_T_part.flags.writeable = camera_T_joint.flags.writeable = False
        self._last_poses = (key, (camera_T_part, camera_T_joint))
        return camera_T_part, camera_T_joint

    def moved_poses(self, camera_T_root: np.ndarray, q: np.ndarray, part: int, states: np.ndarray,
                    parts: list[int]) -> np.ndarray:
        """camera_T_part (K, len(parts), 4, 4) of ``parts`` when the joint moving ``part`` takes each
        of the K ``states`` and every other joint its state in ``q``: one forward kinematics at
        ``q``, the K motions of that one joint applied in the joint frame (a part outside
        ``part``'s subtree keeps its pose)."""
        camera_T_part, camera_T_joint = self.poses(camera_T_root, q)
        states = np.asarray(states, dtype=float)
        pj = self.part_joint[part]
        motion = np.broadcast_to(np.eye(4), (len(states), 4, 4)).copy()
        if pj.angular:
            sin, cos = np.sin(states)[:, None, None], np.cos(states)[:, None, None]
            motion[:, :3, :3] += sin * pj.axis_skew + (1.0 - cos) * pj.axis_skew2
        else:
            motion[:, :3, 3] = states[:, None] * pj.axis
        moved = camera_T_joint[part] @ motion  # (K, 4, 4): the part's frame at each state
        inside = set(self.subtree(part))
        part_T_camera = invert_pose(camera_T_part[part])
        out = np.empty((len(states), len(parts), 4, 4))
        for k, s in enumerate(parts):
            if s == part:
                out[:, k] = moved
            elif s in inside:
                out[:, k] = moved @ (part_T_camera @ camera_T_part[s])
            else:
                out[:, k] = camera_T_part[s]
        return out

    def point_jacobians(self, part: int, camera_T_root: np.ndarray, q: np.ndarray, points_part: np.ndarray,
                        normals_part: np.ndarray | None = None):
        """Moved points y = camera_T_part x (N, 3) and dy/d(root xi) (N, 3, 6), dy/d(chain joints)
        (N, 3, C); with ``normals_part`` also moved normals n (N, 3), dn/dxi (N, 3, 6), dn/dq (N, 3, C)."""
        camera_T_part, camera_T_joint = self.poses(camera_T_root, q)
        pose = camera_T_part[part]
        y = points_part @ pose[:3, :3].T + pose[:3, 3]
        rot_root = camera_T_root[:3, :3]
        # y = R_r p_b + t_r with p_b the point in the root frame; right perturbation of the root
        p_root = (y - camera_T_root[:3, 3]) @ rot_root  # R_r^T (y - t_r)
        j_root = np.empty((len(y), 3, 6))
        j_root[:, :, :3] = -rot_root @ skew(p_root)
        j_root[:, :, 3:] = rot_root
        chain = self.chain[part]
        j_q = np.empty((len(y), 3, len(chain)))
        axes = []
        for c, p in enumerate(chain):
            pj = self.part_joint[p]
            axis_cam = camera_T_joint[p][:3, :3] @ pj.axis
            axes.append((axis_cam, pj.angular))
            if pj.angular:
                j_q[:, :, c] = np.cross(axis_cam, y - camera_T_joint[p][:3, 3])
            else:
                j_q[:, :, c] = axis_cam
        if normals_part is None:
            return y, j_root, j_q
        n = normals_part @ pose[:3, :3].T
        n_root = n @ rot_root
        jn_root = np.zeros((len(y), 3, 6))
        jn_root[:, :, :3] = -rot_root @ skew(n_root)
        jn_q = np.zeros((len(y), 3, len(chain)))
        for c, (axis_cam, angular) in enumerate(axes):
            if angular:
                jn_q[:, :, c] = np.cross(axis_cam, n)
        return y, j_root, j_q, n, jn_root, jn_q
