"""Point-cloud encoders in torch: PointNet++ set abstraction and a plain PointNet.

Set abstraction (Qi et al. 2017): farthest point sampling picks centroids, a ball query groups
neighbours around each, a shared MLP embeds the grouped points (relative coordinates, divided by
the radius, plus the previous level's features), max-pooling summarises each group. All of it is
batched over the leading dimension.

FPS and ball-query indices depend only on distances between points, so they are invariant under a
rigid motion of the cloud: a registration episode computes them once for the source and reuses them
at every step (``SetAbstractionIndices``), paying only for the MLPs afterwards.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["farthest_point_sample", "ball_query", "gather_points", "SharedMLP", "shared_mlp", "max_pool", "SetAbstraction",
           "PointNet2Encoder", "PointNetEncoder", "make_encoder"]


def farthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """Indices (B, npoint) of farthest point sampling of xyz (B, N, 3). The first pick is the point
    farthest from the centroid, so the result does not depend on the order of the points (up to ties).

    A CPU tensor outside autograd takes a numpy loop (:func:`_fps_numpy`), faster at the sizes of an
    episode; its float32 arithmetic is the torch loop's, so both give the same indices (tested)."""
    batch, n, _ = xyz.shape
    if npoint > n:
        raise ValueError(f"farthest_point_sample: expected npoint <= {n} points, got {npoint}")
    centroid = xyz.mean(dim=1, keepdim=True)
    farthest = ((xyz - centroid) ** 2).sum(-1).argmax(-1)
    if xyz.device.type == "cpu" and not xyz.requires_grad:
        return torch.from_numpy(_fps_numpy(xyz.detach().numpy(), npoint, farthest.numpy()))
    idx = torch.empty(batch, npoint, dtype=torch.long, device=xyz.device)
    rows = torch.arange(batch, device=xyz.device)
    min_dist = torch.full((batch, n), float("inf"), dtype=xyz.dtype, device=xyz.device)
    for i in range(npoint):
        idx[:, i] = farthest
        picked = xyz[rows, farthest][:, None, :]
        min_dist = torch.minimum(min_dist, ((xyz - picked) ** 2).sum(-1))
        farthest = min_dist.argmax(-1)
    return idx


_FPS_MATRIX_ELEMENTS = 1 << 22
"""largest B x N x N of the distance matrix that :func:`_fps_numpy` precomputes (16 MB of float32)."""


def _fps_numpy(xyz: np.ndarray, npoint: int, first: np.ndarray) -> np.ndarray:
    """The loop of :func:`farthest_point_sample` in numpy, from the first picks ``first`` (B,).

    The squared distances are those of ``((xyz - xyz[f]) ** 2).sum(-1)``, summed x, y, z in that
    order in float32; small clouds (B x N x N <= 4M) get them all at once as a matrix first, so each
    pick costs two array operations instead of a dozen."""
    batch, n, _ = xyz.shape
    idx = np.empty((batch, npoint), dtype=np.int64)
    rows = np.arange(batch)
    min_dist = np.full((batch, n), np.inf, dtype=xyz.dtype)
    farthest = first
    if batch * n * n <= _FPS_MATRIX_ELEMENTS:
        coords = np.ascontiguousarray(xyz.transpose(0, 2, 1))  # (B, 3, N): contiguous rows broadcast faster
        sq = np.empty((batch, n, n), dtype=xyz.dtype)  # sq[b, f, j]: from point f to point j
        diff = np.empty_like(sq)
        for k in range(3):
            coord = coords[:, k]
            out = sq if k == 0 else diff
            np.subtract(coord[:, None, :], coord[:, :, None], out=out)
            np.multiply(out, out, out=out)
            if k:
                np.add(sq, diff, out=sq)
        for i in range(npoint):
            idx[:, i] = farthest
            np.minimum(min_dist, sq[rows, farthest], out=min_dist)
            farthest = min_dist.argmax(-1)
        return idx
    for i in range(npoint):
        idx[:, i] = farthest
        np.minimum(min_dist, ((xyz - xyz[rows, farthest][:, None, :]) ** 2).sum(-1), out=min_dist)
        farthest = min_dist.argmax(-1)
    return idx


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C) gathered by idx (B, ...) -> (B, ..., C)."""
    batch = points.shape[0]
    flat = idx.reshape(batch, -1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, points.shape[-1]))
    return out.reshape(*idx.shape, points.shape[-1])


def ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """Indices (B, S, nsample) of up to nsample points of xyz (B, N, 3) within ``radius`` of each
    centre (B, S, 3), lowest indices first; groups with fewer points repeat their first member (a
    centre drawn from xyz always finds itself)."""
    n = xyz.shape[1]
    k = min(nsample, n)
    sq = torch.cdist(centres, xyz) ** 2
    order = torch.arange(n, device=xyz.device).expand_as(sq)
    key = torch.where(sq > radius * radius, torch.full_like(order, n), order)
    idx = torch.topk(key, k, dim=-1, largest=False, sorted=True).values
    first = idx[..., :1].expand_as(idx)
    idx = torch.where(idx == n, first, idx)
    if k < nsample:  # pad tiny clouds by repetition
        idx = torch.cat([idx, first[..., :1].expand(*idx.shape[:-1], nsample - k)], dim=-1)
    return idx


def max_pool(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Max over ``dim``. Without autograd it is ``amax`` (faster: no argmax indices);
    with it, ``max(dim).values``, whose gradient goes to one element of a tie (ball-query groups
    repeat points). Both give the same values."""
    return x.amax(dim) if not torch.is_grad_enabled() else x.max(dim=dim).values


class SharedMLP(nn.Sequential):
    """Linear and ReLU layers applied to the last dimension (a 'shared' MLP over points).

    ``forward`` calls the layers' functions itself (``F.linear`` on each Linear's weight and bias,
    ReLU): the same operations as running the modules one after another, without their per-call
    dispatch, which costs more than the arithmetic at an episode's batch of one. Without autograd
    the ReLUs run in place (the same values, one allocation fewer)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        relu = torch.relu if torch.is_grad_enabled() else torch.relu_
        for layer in self:
            x = F.linear(x, layer.weight, layer.bias) if isinstance(layer, nn.Linear) else relu(x)
        return x


def shared_mlp(widths: Sequence[int], last_relu: bool = True) -> SharedMLP:
    """Linear + ReLU layers of ``widths`` (no ReLU after the last Linear unless ``last_relu``)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if last_relu or i < len(widths) - 2:
            layers.append(nn.ReLU())
    return SharedMLP(*layers)


class SetAbstraction(nn.Module):
    """One set-abstraction level: FPS -> ball query -> grouping -> shared MLP -> max-pool."""

    def __init__(self, npoint: int, radius: float, nsample: int, in_channels: int, widths: Sequence[int]):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.mlp = shared_mlp([in_channels + 3, *widths])
        self.out_channels = widths[-1]

    def indices(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        centre_idx = farthest_point_sample(xyz, self.npoint)
        group_idx = ball_query(xyz, gather_points(xyz, centre_idx), self.radius, self.nsample)
        return centre_idx, group_idx

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None,
                idx: tuple[torch.Tensor, torch.Tensor] | None = None):
        """xyz (B, N, 3), features (B, N, C) or None -> (centres (B, S, 3), features (B, S, C'), idx)."""
        if idx is None:
            idx = self.indices(xyz)
        centre_idx, group_idx = idx
        centres = gather_points(xyz, centre_idx)
        grouped = (gather_points(xyz, group_idx) - centres[:, :, None, :]) / self.radius
        if features is not None:
            grouped = torch.cat([grouped, gather_points(features, group_idx)], dim=-1)
        return centres, max_pool(self.mlp(grouped), 2), idx


class PointNet2Encoder(nn.Module):
    """PointNet++ (single-scale grouping): SA levels, then a global SA over what is left.

    ``forward(xyz, idx=None)`` returns (embedding (B, D), idx); pass the returned idx back to reuse
    the sampling and grouping of a rigidly moved copy of the same cloud."""

    def __init__(self, npoints: Sequence[int], radii: Sequence[float], nsamples: Sequence[int],
                 mlps: Sequence[Sequence[int]], global_mlp: Sequence[int]):
        super().__init__()
        levels, channels = [], 0
        for npoint, radius, nsample, widths in zip(npoints, radii, nsamples, mlps):
            levels.append(SetAbstraction(npoint, radius, nsample, channels, widths))
            channels = widths[-1]
        self.levels = nn.ModuleList(levels)
        self.global_mlp = shared_mlp([channels + 3, *global_mlp])
        self.out_dim = global_mlp[-1]

    def indices(self, xyz: torch.Tensor) -> list:
        """The sampling and grouping indices ``forward`` would return, without the MLPs."""
        out = []
        for level in self.levels:
            centre_idx, group_idx = level.indices(xyz)
            out.append((centre_idx, group_idx))
            xyz = gather_points(xyz, centre_idx)
        return out

    def forward(self, xyz: torch.Tensor, idx: list | None = None):
        features = None
        out_idx = []
        for i, level in enumerate(self.levels):
            xyz, features, level_idx = level(xyz, features, None if idx is None else idx[i])
            out_idx.append(level_idx)
        pooled = max_pool(self.global_mlp(torch.cat([xyz, features], dim=-1)), 1)
        return pooled, out_idx


class PointNetEncoder(nn.Module):
    """Plain PointNet: a shared MLP on every point, max-pooled; invariant to the order of points."""

    def __init__(self, widths: Sequence[int], global_mlp: Sequence[int]):
        super().__init__()
        self.point_mlp = shared_mlp([3, *widths])
        self.global_mlp = shared_mlp([widths[-1], *global_mlp])
        self.out_dim = global_mlp[-1]

    def indices(self, xyz: torch.Tensor) -> list:
        return []

    def forward(self, xyz: torch.Tensor, idx: list | None = None):
        return self.global_mlp(max_pool(self.point_mlp(xyz), 1)), []


def make_encoder(config) -> nn.Module:
    """The encoder a :class:`~policies.config.ReaperConfig` asks for."""
    if config.encoder == "pointnet":
        widths = [w for mlp in config.sa_mlps for w in mlp]
        return PointNetEncoder(widths, config.global_mlp)
    return PointNet2Encoder(config.sa_npoints, config.sa_radius, config.sa_nsample, config.sa_mlps,
                            config.global_mlp)
