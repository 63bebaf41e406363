"""ReaperPolicy: a shared (siamese) encoder embeds the moved source and the target; the two
embeddings and the one-hot magnitude level form the state of Eq. 1's heads."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policies.config import ReaperConfig
from policies.encoder import make_encoder
from policies.heads import PolicyHeads

__all__ = ["PolicyOutput", "ReaperPolicy", "normalise"]


@dataclass
class PolicyOutput:
    rotation_logits: torch.Tensor
    translation_logits: torch.Tensor
    value: torch.Tensor


def normalise(points: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """(points - centre) / scale as float32: the network's input frame."""
    return ((points - centre) / scale).astype(np.float32)


class ReaperPolicy(nn.Module):
    def __init__(self, config: ReaperConfig):
        super().__init__()
        self.config = config
        self.encoder = make_encoder(config)
        dim = self.encoder.out_dim
        self.heads = PolicyHeads(2 * dim + config.num_levels, config.head_hidden)

    def encode(self, xyz: torch.Tensor, idx: list | None = None):
        """Embedding (B, D) of normalised clouds (B, N, 3) and the reusable sampling indices."""
        return self.encoder(xyz, idx)

    def heads_from_features(self, source_features: torch.Tensor, target_features: torch.Tensor,
                            level: torch.Tensor) -> PolicyOutput:
        onehot = F.one_hot(level.long().clamp(0, self.config.num_levels - 1), self.config.num_levels).to(source_features.dtype)
        state = torch.cat([source_features, target_features, onehot], dim=-1)
        return PolicyOutput(*self.heads(state))

    def forward(self, source: torch.Tensor, target: torch.Tensor, level: torch.Tensor) -> PolicyOutput:
        """source (B, N, 3) model points moved by the current estimate, target (B, M, 3) observed
        points, both normalised; level (B,) magnitude level."""
        return self.heads_from_features(self.encode(source)[0], self.encode(target)[0], level)
