"""The expert of imitation learning: labels of both heads at any state of an episode.

It knows the true pose. The truth expert (the paper's) labels, per head, the primitive whose
candidate pose is nearest the truth (:func:`artpose.actions.expert_costs`, mean point displacement,
and :func:`artpose.actions.head_labels`, the environment's rule), or none when no primitive of that
kind gets closer; the 'plane' variant measures only the displacement of the visible source points
along their normals; the 'chamfer' expert labels the move that lowers the target-to-source chamfer most.
"""
from __future__ import annotations

import numpy as np

from artpose.actions import (NUM_ACTIONS, NUM_MOVES, STOP, RegistrationState, candidate_poses, expert_costs,
                             head_labels)
from policies.context import EpisodeContext
from policies.heads import NONE

__all__ = ["expert_labels", "expert_soft_labels"]


def _chamfer_gains(ctx: EpisodeContext, state: RegistrationState) -> np.ndarray:
    """(12,) drop of the target-to-source chamfer (the scorer's) of each candidate move."""
    candidates = candidate_poses(state.target_T_source, state.level, ctx.steps, ctx.pivot_source)
    return ctx.scorer(state.target_T_source) - ctx.scorer(candidates)


def _plane_distance(ctx: EpisodeContext, poses: np.ndarray) -> np.ndarray | float:
    """Mean |normal . displacement| of the visible source points between ``poses`` and the truth
    (what a partial view can show: sliding along a surface is left out)."""
    poses = np.asarray(poses, dtype=float)
    single = poses.ndim == 2
    poses = poses.reshape(-1, 4, 4)
    true = ctx.problem.target_T_source
    points, normals = ctx.plane_points[:, 0], ctx.plane_points[:, 1] @ true[:3, :3].T
    diff = poses - true[None]
    disp = np.einsum("kij,nj->kni", diff[:, :3, :3], points) + diff[:, None, :3, 3]
    out = np.abs(np.einsum("kni,ni->kn", disp, normals)).mean(axis=-1)
    return float(out[0]) if single else out


def _truth_costs(ctx: EpisodeContext, state: RegistrationState) -> np.ndarray:
    """(13,) distances to the true pose after each action from ``state`` (stop: ``state`` itself):
    the mean point displacement of the encoder's source points (:func:`artpose.actions.expert_costs`,
    the environment's expert), or for the 'plane' expert the normal displacement of its visible points."""
    if ctx.plane_points is None:
        return expert_costs(state, ctx.problem.target_T_source, ctx.steps, ctx.pivot_source, ctx.net_source)
    costs = np.empty(NUM_ACTIONS)
    costs[:NUM_MOVES] = _plane_distance(ctx, candidate_poses(state.target_T_source, state.level, ctx.steps,
                                                              ctx.pivot_source))
    costs[STOP] = _plane_distance(ctx, state.target_T_source)
    return costs


def _uses_chamfer(ctx: EpisodeContext, state: RegistrationState) -> bool:
    return ctx.chamfer_expert_from is not None and state.level >= ctx.chamfer_expert_from


def expert_labels(ctx: EpisodeContext, state: RegistrationState) -> tuple[int, int]:
    """(rotation label, translation label) of the expert at ``state`` (head indices, NONE = 6).

    The truth expert (default) labels the primitive whose candidate pose is nearest the true pose;
    from level ``ctx.chamfer_expert_from`` on, the chamfer expert labels the one that lowers the
    target-to-source chamfer most (what the greedy agent would do), none when no move lowers it."""
    if _uses_chamfer(ctx, state):
        gain = _chamfer_gains(ctx, state)
        rot, trans = int(np.argmax(gain[:6])), int(np.argmax(gain[6:]))
        return (rot if gain[rot] > 0 else NONE), (trans if gain[6 + trans] > 0 else NONE)
    return head_labels(_truth_costs(ctx, state))


def expert_soft_labels(ctx: EpisodeContext, state: RegistrationState, temperature: float) -> tuple[np.ndarray, np.ndarray]:
    """Soft labels (7,) per head at ``state``: softmax over [gain of each primitive, 0 for none] /
    (temperature x the head's largest |gain|), gain = pose distance to the truth now minus after the
    move (what :func:`expert_labels` takes the argmax of), or the drop of the chamfer for the chamfer expert."""
    if _uses_chamfer(ctx, state):
        gain = _chamfer_gains(ctx, state)
    else:
        costs = _truth_costs(ctx, state)
        gain = costs[STOP] - costs[:NUM_MOVES]
    out = []
    for head in (gain[:6], gain[6:12]):
        logits = np.append(head, 0.0) / (temperature * max(float(np.abs(head).max()), 1e-12))
        p = np.exp(logits - logits.max())
        out.append((p / p.sum()).astype(np.float32))
    return out[0], out[1]
