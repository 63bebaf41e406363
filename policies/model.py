"""ReaperPolicy: a shared (siamese) encoder embeds the moved source and the target; the two
embeddings, a residual embedding of the misalignment and the one-hot magnitude level form the
state of Eq. 1's heads.

Residual branch (``config.residual``): per target point, the point-to-plane residual to the nearest
point of a dense copy of the moved source, its lever arm and torque about the source centroid,
in coarse units and zoomed by the current level's step size
(:func:`policies.residual.residual_inputs`), go through a shared MLP and are max- and mean-pooled.
The zoom makes the decision "does one step this way help?" look alike at every level; the network
still scores no candidate move (the greedy agent's per-step cost).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from policies.config import ReaperConfig
from policies.encoder import make_encoder, max_pool, shared_mlp
from policies.heads import PolicyHeads

__all__ = ["PolicyOutput", "ReaperPolicy"]


@dataclass
class PolicyOutput:
    rotation_logits: torch.Tensor
    translation_logits: torch.Tensor
    value: torch.Tensor | None


class ReaperPolicy(nn.Module):
    def __init__(self, config: ReaperConfig):
        super().__init__()
        self.config = config
        self.encoder = make_encoder(config)
        self.norm = nn.LayerNorm(2 * self.encoder.out_dim)
        dim = 2 * self.encoder.out_dim + config.num_levels
        if config.residual:
            self.residual = shared_mlp([13, *config.residual_mlp])
            self.residual_norm = nn.LayerNorm(2 * config.residual_mlp[-1])
            dim += 2 * config.residual_mlp[-1] + 13
            # the Gauss-Newton row, alone and per level, straight to both heads' logits
            self.direct = shared_mlp([13 * (config.num_levels + 1) + config.num_levels, 128, 2 * 7], last_relu=False)
            # structured prior: the logit of "move along +/- axis a" is +/- alpha_level * (zoomed GN step)_a,
            # the logit of "none" beta_level; initialised so that moves start where one GN step of at
            # least half this level's step size points (a hand policy), imitation then corrects it
            self.prior_gain = nn.Parameter(torch.full((config.num_levels, 2), 4.0))
            self.prior_none = nn.Parameter(torch.full((config.num_levels, 2), 2.0))
        self.coarse_radius = float(config.sa_radius[0])
        self.heads = PolicyHeads(dim, config.head_hidden)

    def encode(self, xyz: torch.Tensor, idx: list | None = None):
        """Embedding (B, D) of normalised clouds (B, N, 3) and the reusable sampling indices."""
        return self.encoder(xyz, idx)

    def heads_from_features(self, source_features: torch.Tensor, target_features: torch.Tensor,
                            level: torch.Tensor, residual: torch.Tensor | None = None,
                            with_value: bool = True) -> PolicyOutput:
        """Logits of both heads (and the value unless ``with_value=False``: then ``value`` is None)."""
        level = level.long().clamp(0, self.config.num_levels - 1)
        onehot = F.one_hot(level, self.config.num_levels).to(source_features.dtype)
        parts = [self.norm(torch.cat([source_features, target_features], dim=-1)), onehot]
        if self.config.residual:
            if residual is None:
                raise TypeError("residual: expected the (B, M + 1, 13) residual inputs that this policy's residual "
                                "branch reads (its config has residual=True)")
            h = self.residual(residual[:, :-1])
            gn = residual[:, -1]
            parts += [self.residual_norm(torch.cat([max_pool(h, 1), h.mean(dim=1)], dim=-1)), gn]
        rotation, translation, value = self.heads(torch.cat(parts, dim=-1), with_value)
        if self.config.residual:
            direct = self.direct(torch.cat([gn, onehot, (gn[:, :, None] * onehot[:, None, :]).flatten(1)], dim=-1))
            rotation, translation = rotation + direct[:, :7], translation + direct[:, 7:]
            signs = torch.tensor([1.0, -1.0], dtype=gn.dtype)
            for head, (lo, which) in enumerate(((0, "r"), (3, "t"))):
                moves = (gn[:, lo:lo + 3, None] * signs).flatten(1) * self.prior_gain[level, head, None]
                prior = torch.cat([moves, self.prior_none[level, head, None]], dim=-1)
                if which == "r":
                    rotation = rotation + prior
                else:
                    translation = translation + prior
        return PolicyOutput(rotation, translation, value)

    def forward(self, source: torch.Tensor, target: torch.Tensor, level: torch.Tensor,
                residual: torch.Tensor | None = None, source_idx: list | None = None,
                target_idx: list | None = None) -> PolicyOutput:
        """source (B, N, 3) model points moved by the current estimate, target (B, M, 3) observed
        points, both normalised; level (B,) magnitude level; residual (B, M + 1, 13) residual inputs
        (:func:`policies.residual.residual_inputs`); optional encoder indices to skip FPS/ball query."""
        return self.heads_from_features(self.encode(source, source_idx)[0], self.encode(target, target_idx)[0],
                                        level, residual)
