"""The expert of the registration MDP: the imitation labels of Eq. 1.

:func:`expert_costs` scores every action by the pose distance to the truth it leaves;
:func:`best_action` and :func:`head_labels` turn those costs into labels (one MDP action, or the
rotation and translation heads of a policy step); :class:`Expert` holds the labelling rules (truth,
plane, chamfer, soft labels) of one episode.
"""
from __future__ import annotations

import numpy as np

from artpose.actions import (
    NO_MOVE, NUM_ACTIONS, NUM_MOVES, STOP, ChamferScorer, RegistrationState, StepSizes, apply_action,
    candidate_poses, pose_distance, subsample_rows,
)
from artpose.errors import ConfigError
from artpose.geometry import check_rigid

__all__ = ["expert_costs", "best_action", "head_labels", "expert_action", "Expert"]


def expert_costs(state: RegistrationState, true_target_T_source: np.ndarray, steps: StepSizes,
                 pivot_source: np.ndarray, points_source: np.ndarray) -> np.ndarray:
    """Pose distance (metres, :func:`pose_distance` over ``points_source``) to the truth after each of
    the 13 actions from ``state``; stop keeps the current pose, so its cost is the current distance."""
    costs = np.empty(NUM_ACTIONS)
    costs[:NUM_MOVES] = pose_distance(candidate_poses(state.target_T_source, state.level, steps, pivot_source),
                                      true_target_T_source, points_source)
    costs[STOP] = pose_distance(state.target_T_source, true_target_T_source, points_source)
    return costs


def best_action(costs: np.ndarray) -> int:
    """The move of lowest cost (13 :func:`expert_costs`), or stop (= refine) when none costs less than staying."""
    best = int(np.argmin(costs[:NUM_MOVES]))
    return best if costs[best] < costs[STOP] else STOP


def head_labels(costs: np.ndarray) -> tuple[int, int]:
    """(rotation label, translation label) of 13 costs (:func:`expert_costs`) for Eq. 1's two
    cross-entropy terms: the rotation action 0-5 of lowest cost and the translation action 6-11 of
    lowest cost shifted to 0-5; :data:`NO_MOVE` (6) where no move of that kind costs less than stop."""
    rot = int(np.argmin(costs[0:6]))
    trans = int(np.argmin(costs[6:12]))
    return (rot if costs[rot] < costs[STOP] else NO_MOVE), (trans if costs[6 + trans] < costs[STOP] else NO_MOVE)


def expert_action(state: RegistrationState, true_target_T_source: np.ndarray, steps: StepSizes,
                  pivot_source: np.ndarray, points_source: np.ndarray) -> int:
    """The move that brings the estimate nearest the truth, or stop (= refine) when none gets closer."""
    return best_action(expert_costs(state, true_target_T_source, steps, pivot_source, points_source))


class Expert:
    """Knows the true pose and labels any state: the imitation targets of Eq. 1.

    ``costs(state)``: the 13 distances to the truth after each action (lower is better; stop keeps
    the pose), by default the mean displacement (metres) of ``source_points`` (source frame; at most
    ``max_points`` of them, drawn by ``seed``; None keeps all); ``action(state)`` the best single
    action (:func:`best_action`); ``labels(state)`` the rotation and translation labels of Eq. 1
    (:func:`head_labels`); ``soft_labels(state, temperature)`` their softened form.

    Two other rules, which the policy's training may choose:
    - ``plane_normals`` (N, 3), unit normals of ``source_points`` (source frame): the distance is the
      mean |normal . displacement| of those points (sliding along the surface costs nothing: what a
      partial view can show);
    - ``chamfer`` = (scorer, level): from that level on the labels are the moves that lower the
      scorer's chamfer distance most (what the greedy agent would do), none where no move lowers it.
    """

    def __init__(self, true_target_T_source: np.ndarray, source_points: np.ndarray, steps: StepSizes,
                 pivot_source: np.ndarray | None = None, max_points: int | None = 256, seed: int = 0,
                 plane_normals: np.ndarray | None = None, chamfer: tuple[ChamferScorer, int] | None = None):
        self.true_target_T_source = check_rigid(true_target_T_source, "true_target_T_source")
        source_points = np.asarray(source_points, dtype=float)
        self.pivot_source = source_points.mean(axis=0) if pivot_source is None else np.asarray(pivot_source, float)
        if plane_normals is not None and len(plane_normals) != len(source_points):
            raise ConfigError(f"plane_normals: expected one normal per source point ({len(source_points)}), "
                              f"got {len(plane_normals)}")
        rows = slice(None)
        if max_points is not None and len(source_points) > max_points:
            rows = subsample_rows(len(source_points), max_points, np.random.default_rng(seed))
        self.points = source_points[rows]
        self.plane_normals = None  # in the camera frame at the true pose
        if plane_normals is not None:
            self.plane_normals = np.asarray(plane_normals, dtype=float)[rows] @ self.true_target_T_source[:3, :3].T
        self.steps = steps
        self.chamfer = chamfer

    def distance(self, poses: np.ndarray) -> np.ndarray | float:
        """Distance (metres) of ``poses`` ((4,4) or (K,4,4)) to the truth, by the expert's rule."""
        if self.plane_normals is None:
            return pose_distance(poses, self.true_target_T_source, self.points)
        poses = np.asarray(poses, dtype=float)
        single = poses.ndim == 2
        poses = poses.reshape(-1, 4, 4)
        diff = poses - self.true_target_T_source[None]
        disp = np.einsum("kij,nj->kni", diff[:, :3, :3], self.points) + diff[:, None, :3, 3]
        out = np.abs(np.einsum("kni,ni->kn", disp, self.plane_normals)).mean(axis=-1)
        return float(out[0]) if single else out

    def costs(self, state: RegistrationState) -> np.ndarray:
        """(13,) distances to the truth after each action from ``state`` (stop: ``state`` itself)."""
        if self.plane_normals is None:
            return expert_costs(state, self.true_target_T_source, self.steps, self.pivot_source, self.points)
        costs = np.empty(NUM_ACTIONS)
        costs[:NUM_MOVES] = self.distance(candidate_poses(state.target_T_source, state.level, self.steps,
                                                          self.pivot_source))
        costs[STOP] = self.distance(state.target_T_source)
        return costs

    def uses_chamfer(self, state: RegistrationState) -> bool:
        """Whether ``state`` is labelled by the chamfer rule (its level is at or past the rule's)."""
        return self.chamfer is not None and state.level >= self.chamfer[1]

    def chamfer_gains(self, state: RegistrationState) -> np.ndarray:
        """(12,) drop of the chamfer rule's chamfer distance (metres) by each move from ``state``."""
        scorer = self.chamfer[0]
        return scorer(state.target_T_source) - scorer(candidate_poses(state.target_T_source, state.level,
                                                                      self.steps, self.pivot_source))

    def action(self, state: RegistrationState) -> int:
        """The single action (0-12) nearest the truth: the label of the one-action environment."""
        return best_action(self.costs(state))

    def labels(self, state: RegistrationState) -> tuple[int, int]:
        """(rotation label, translation label) for Eq. 1's two cross-entropy terms: the best rotation
        action 0-5 and the best translation action 6-11 shifted to 0-5; :data:`NO_MOVE` (6) in either
        means that no move of that kind gets closer to the truth (or, by the chamfer rule, lowers the chamfer)."""
        if self.uses_chamfer(state):
            gain = self.chamfer_gains(state)
            rot, trans = int(np.argmax(gain[:6])), int(np.argmax(gain[6:]))
            return (rot if gain[rot] > 0 else NO_MOVE), (trans if gain[6 + trans] > 0 else NO_MOVE)
        return head_labels(self.costs(state))

    def soft_labels(self, state: RegistrationState, temperature: float) -> tuple[np.ndarray, np.ndarray]:
        """Soft labels (7,) float32 per head: softmax over [gain of each primitive, 0 for none] /
        (temperature x the head's largest |gain|), gain = the distance now minus after the move (what
        :meth:`labels` takes the argmax of), or the drop of the chamfer by the chamfer rule."""
        if self.uses_chamfer(state):
            gain = self.chamfer_gains(state)
        else:
            costs = self.costs(state)
            gain = costs[STOP] - costs[:NUM_MOVES]
        out = []
        for head in (gain[:6], gain[6:12]):
            logits = np.append(head, 0.0) / (temperature * max(float(np.abs(head).max()), 1e-12))
            p = np.exp(logits - logits.max())
            out.append((p / p.sum()).astype(np.float32))
        return out[0], out[1]

    def rollout(self, state: RegistrationState, max_steps: int = 500) -> list[tuple[RegistrationState, int]]:
        """(state, expert action) pairs from ``state`` until stop at the finest level or ``max_steps``."""
        out = []
        while not state.done and state.step < max_steps:
            action = self.action(state)
            out.append((state, action))
            state = apply_action(state, action, self.steps, self.pivot_source)
        return out

    def __repr__(self) -> str:
        rule = "plane" if self.plane_normals is not None else "truth"
        if self.chamfer is not None:
            rule += f", chamfer from level {self.chamfer[1]}"
        return f"Expert(levels={self.steps.num_levels}, points={len(self.points)}, rule={rule})"
