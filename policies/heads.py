"""Heads of Eq. 1: a rotation head and a translation head over the MDP's 12 motion primitives, and
a value head for RL.

Each step applies one rotation primitive and one translation primitive, as in the paper's
trajectory S = {(R_i, t_i)}. The rotation head chooses among the 6 rotation actions (MDP actions
0-5) or "none"; the translation head among the 6 translations (MDP actions 6-11) or "none". Both
"none" together is the MDP's stop (action 12).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from artpose.actions import NO_MOVE, paired_actions
from policies.encoder import shared_mlp

__all__ = ["NONE", "NUM_HEAD_ACTIONS", "STOP_ACTION", "to_mdp_actions", "from_mdp_action",
           "PolicyHeads", "imitation_loss"]

NUM_HEAD_ACTIONS = 7
"""classes per head: 6 primitives + none."""
NONE = NO_MOVE
"""head index (6) meaning 'no primitive of this kind this step' (the expert's label for it)."""
STOP_ACTION = 12


to_mdp_actions = paired_actions
"""MDP actions (0-12) of one policy step: [rotation?, translation?], or [12] (stop) when both are none."""


def from_mdp_action(action: int) -> tuple[int, int]:
    """(rotation head index, translation head index) of a single MDP action."""
    if 0 <= action < 6:
        return int(action), NONE
    if 6 <= action < 12:
        return NONE, int(action) - 6
    return NONE, NONE


class PolicyHeads(nn.Module):
    """state (B, S) -> rotation logits (B, 7), translation logits (B, 7), value (B,)."""

    def __init__(self, state_dim: int, hidden: int):
        super().__init__()
        self.trunk = shared_mlp([state_dim, hidden, hidden])
        self.rotation = nn.Linear(hidden, NUM_HEAD_ACTIONS)
        self.translation = nn.Linear(hidden, NUM_HEAD_ACTIONS)
        self.value = shared_mlp([state_dim, hidden, 1], last_relu=False)

    def forward(self, state: torch.Tensor, with_value: bool = True):
        """``with_value=False`` skips the value head (greedy inference) and returns None for it."""
        h = self.trunk(state)
        value = self.value(state).squeeze(-1) if with_value else None
        rotation, translation = self.rotation, self.translation
        return F.linear(h, rotation.weight, rotation.bias), F.linear(h, translation.weight, translation.bias), value


def imitation_loss(rotation_logits: torch.Tensor, translation_logits: torch.Tensor,
                   rotation_labels: torch.Tensor, translation_labels: torch.Tensor,
                   lambda_r: float = 0.3, lambda_t: float = 0.7) -> torch.Tensor:
    """Eq. 1: lambda_r * CE(rotation) + lambda_t * CE(translation), averaged over the batch. Labels are
    class ids (B,) or soft labels (B, 7) (probabilities)."""
    return (lambda_r * F.cross_entropy(rotation_logits, rotation_labels)
            + lambda_t * F.cross_entropy(translation_logits, translation_labels))
