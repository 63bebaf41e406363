"""The expert of imitation learning, as a training episode's context makes it.

The expert itself is the environment's (:class:`artpose.expert.Expert`): it knows the true pose and
labels, per head, the primitive whose candidate pose is nearest the truth (mean displacement of the
encoder's source points), or none when no primitive of that kind gets closer. A training config
may choose its other rules: 'plane' measures only the displacement of the visible source points
along their normals; from ``chamfer_expert_from`` on, the move that lowers the target-to-source
chamfer most is the label.
"""
from __future__ import annotations

import numpy as np

from artpose.actions import RegistrationState
from artpose.expert import Expert
from policies.context import EpisodeContext

__all__ = ["context_expert", "expert_labels", "expert_soft_labels"]


def context_expert(ctx: EpisodeContext) -> Expert | None:
    """The expert of an episode (None when its problem has no true pose): on the encoder's source
    points (``ctx.net_source``), or with the 'plane' rule on ``ctx.plane_points`` and their normals,
    and the chamfer rule of ``ctx.scorer`` from ``ctx.chamfer_expert_from`` on."""
    truth = ctx.problem.target_T_source
    if truth is None:
        return None
    chamfer = None if ctx.chamfer_expert_from is None else (ctx.scorer, ctx.chamfer_expert_from)
    if ctx.plane_points is None:
        return Expert(truth, ctx.net_source, ctx.steps, ctx.pivot_source, max_points=None, chamfer=chamfer)
    return Expert(truth, ctx.plane_points[:, 0], ctx.steps, ctx.pivot_source, max_points=None,
                  plane_normals=ctx.plane_points[:, 1], chamfer=chamfer)


def _plane_distance(ctx: EpisodeContext, poses: np.ndarray) -> np.ndarray | float:
    """Mean |normal . displacement| of the 'plane' expert's visible source points between ``poses``
    and the truth (what a partial view can show: sliding along a surface is left out)."""
    return context_expert(ctx).distance(poses)


def expert_labels(ctx: EpisodeContext, state: RegistrationState) -> tuple[int, int]:
    """(rotation label, translation label) of the episode's expert at ``state`` (head indices, NONE = 6)."""
    return context_expert(ctx).labels(state)


def expert_soft_labels(ctx: EpisodeContext, state: RegistrationState,
                       temperature: float) -> tuple[np.ndarray, np.ndarray]:
    """Soft labels (7,) per head of the episode's expert at ``state`` (:meth:`artpose.expert.Expert.soft_labels`)."""
    return context_expert(ctx).soft_labels(state, temperature)
