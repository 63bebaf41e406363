"""A lazily filled voxel distance field of a point cloud: the distance-transform form of the chamfer.

Classical chamfer matching (Barrow et al. 1977, Borgefors 1988) reads each data point's distance to
the model from a precomputed distance transform instead of searching a tree. Here the transform is
filled on demand: the grid is split into blocks of ``block`` cells, and the first lookup that lands
in a block fills that block's corners with exact nearest-neighbour distances (one KD-tree query).
Later lookups there are trilinear interpolations (``scipy.ndimage.map_coordinates``), which costs a
fraction of a tree search. Points outside the grid fall back to the exact KD-tree distance.

The distance to a point set is 1-Lipschitz, so an interpolated value differs from the exact one by
at most ``sqrt(3) * voxel`` (metres); the interpolation also smooths the kinks of the exact
nearest-neighbour distance, which helps descent with fixed-size steps.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

from artpose.errors import ConfigError
from artpose.geometry import NearestNeighbours

__all__ = ["DistanceField"]


class DistanceField:
    """Distances (metres) from query points to ``tree``'s points via a voxel grid of size ``voxel``
    (metres) covering the points' bounding box plus ``margin`` (metres); at most ``max_cells`` cells
    per axis (the voxel grows to respect it)."""

    def __init__(self, tree: NearestNeighbours, voxel: float, margin: float, block: int = 4, max_cells: int = 128):
        if not (np.isfinite(voxel) and voxel > 0 and np.isfinite(margin) and margin >= 0 and block >= 1):
            raise ConfigError(f"DistanceField: expected voxel > 0, margin >= 0, block >= 1, got {voxel}, {margin}, {block}")
        lower, upper = tree.bounds
        self.tree, self.block = tree, int(block)
        self.origin = lower - margin
        extent = upper + margin - self.origin
        self.voxel = float(max(voxel, extent.max() / max_cells))
        cells = np.ceil(extent / self.voxel).astype(np.int64)
        self.num_blocks = cells // self.block + 1
        self.grid = np.zeros(self.num_blocks * self.block + 1)  # corner values
        self.filled = np.zeros(int(np.prod(self.num_blocks)), dtype=bool)
        self._upper = np.array(self.grid.shape, dtype=float) - 1.0
        self._block_strides = np.array([self.num_blocks[1] * self.num_blocks[2], self.num_blocks[2], 1])
        r = np.arange(self.block + 1)
        self._block_corners = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        self.exact_queries = 0  # how many KD-tree distances were computed (fills and fallbacks)

    def _fill(self, blocks: np.ndarray) -> None:
        first = np.stack(np.unravel_index(blocks, self.num_blocks), axis=1) * self.block
        corners = (first[:, None, :] + self._block_corners[None]).reshape(-1, 3)
        self.grid[corners[:, 0], corners[:, 1], corners[:, 2]] = self.tree.query(corners * self.voxel + self.origin)[0]
        self.filled[blocks] = True
        self.exact_queries += len(corners)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Distances (...,) of query points (..., 3)."""
        flat = np.asarray(points, dtype=float).reshape(-1, 3)
        cell = (flat - self.origin) * (1.0 / self.voxel)
        inside = np.all((cell >= 0) & (cell < self._upper), axis=1)
        all_inside = bool(inside.all())
        out = np.empty(len(flat))
        if not all_inside:
            out[~inside] = self.tree.query(flat[~inside])[0]
            self.exact_queries += int((~inside).sum())
            cell = cell[inside]
        block = cell.astype(np.int64) // self.block
        ids = block[:, 0] * self._block_strides[0] + block[:, 1] * self._block_strides[1] + block[:, 2]
        missing = ~self.filled[ids]
        if missing.any():
            self._fill(np.unique(ids[missing]))
        values = map_coordinates(self.grid, cell.T, order=1, mode="nearest", prefilter=False)
        if all_inside:
            out = values
        else:
            out[inside] = values
        return out.reshape(np.shape(points)[:-1])

    def __repr__(self) -> str:
        return (f"DistanceField(voxel={self.voxel:.4g} m, grid={tuple(self.grid.shape)}, "
                f"filled_blocks={int(self.filled.sum())}/{len(self.filled)})")
