"""Greedy inference: one policy step (the moved source's embedding + both heads' logits, no value
head), run eagerly.

A step comes in two halves, ``encode`` and ``heads``, so that a step at an unchanged pose (after a
stop, only the level moves on) reuses the source embedding. The halves run the policy's own
modules, so their logits are the network's; greedy episodes call them under
``torch.inference_mode()`` (:func:`policies.rollout.run_episodes`).
"""
from __future__ import annotations

import torch

from policies.model import ReaperPolicy

__all__ = ["GreedyStep"]


class GreedyStep:
    """``step(source, idx, target_features, level, residual) -> (rotation_logits, translation_logits)``,
    also in two halves: ``encode(source, idx)`` (the moved source's embedding (B, D)) and
    ``heads(source_features, target_features, level, residual)`` (the logits (B, 7) of each head,
    without the value head). ``source`` (B, N, 3): normalised clouds; ``idx``: the encoder's
    sampling and grouping indices of those clouds, or None. Building one puts ``policy`` in eval mode.
    """

    def __init__(self, policy: ReaperPolicy):
        self.policy = policy.eval()

    def encode(self, source: torch.Tensor, idx: list | None) -> torch.Tensor:
        return self.policy.encode(source, idx or None)[0]

    def heads(self, source_features: torch.Tensor, target_features: torch.Tensor, level: torch.Tensor,
              residual: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.policy.heads_from_features(source_features, target_features, level, residual, with_value=False)
        return out.rotation_logits, out.translation_logits

    def __call__(self, source: torch.Tensor, idx: list | None, target_features: torch.Tensor,
                 level: torch.Tensor, residual: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.heads(self.encode(source, idx), target_features, level, residual)
