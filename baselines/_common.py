"""Pieces the classical registrars share: the object scale, a per-source cache, the final scores.

Thresholds, voxel sizes and step sizes of every baseline are fractions of a *scale* (metres): the
object diagonal when the caller gives one, else the bounding-box diagonal of the source cloud, so the
same registrar works on a 0.15 m pair of eyeglasses and a 1 m cabinet.
"""
from __future__ import annotations

import atexit
import time
import weakref
import zlib
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

from artpose.errors import RegistrationError
from artpose.geometry import NearestNeighbours, bounding_box_diagonal, invert_pose
from artpose.registration import RegistrationResult, alignment_scores

__all__ = ["resolve_scale", "SourceCache", "make_result", "pose_change", "INLIER_FRACTION"]

# reported fitness / inlier RMSE count target points within this fraction of the scale of the
# model, the same for every classical registrar so their scores compare
INLIER_FRACTION = 0.05


def resolve_scale(source: np.ndarray, scale: float | None) -> float:
    """The length (metres) thresholds are fractions of: ``scale`` if given, else the source diagonal."""
    if scale is not None:
        if not np.isfinite(scale) or scale <= 0:
            raise RegistrationError(f"scale: expected a positive length in metres, got {scale!r}")
        return float(scale)
    diagonal = bounding_box_diagonal(source)
    if diagonal <= 0:
        raise RegistrationError("source: expected points spanning a volume, all points coincide")
    return diagonal


class SourceCache:
    """What a registrar prepares from a source cloud (KD-tree, normals, voxel map), kept for the
    last few distinct sources so repeated calls on one model part pay for it once.

    Keyed by shape and CRC of the bytes and checked against a stored copy, so a source array
    edited in place or freed and reallocated is never served stale data.
    """

    def __init__(self, build: Callable[[np.ndarray], Any], size: int = 8):
        self._build = build
        self._size = size
        self._entries: OrderedDict[tuple, tuple[np.ndarray, Any]] = OrderedDict()
        _LIVE_CACHES.add(self)

    def get(self, source: np.ndarray) -> Any:
        source = np.ascontiguousarray(source, dtype=np.float64)
        key = (source.shape, zlib.crc32(source.view(np.uint8)))
        hit = self._entries.get(key)
        if hit is not None and np.array_equal(hit[0], source):
            self._entries.move_to_end(key)
            return hit[1]
        value = self._build(source)
        self._entries[key] = (source.copy(), value)
        while len(self._entries) > self._size:
            self._entries.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        self._entries.clear()


# Open3D objects (KNN indices, tensors) still held when the interpreter shuts down outlive Open3D's
# own memory manager, which then reports them as leaks and makes the process exit with status 1.
# Emptying every live cache at exit frees them while Open3D is still there.
_LIVE_CACHES: "weakref.WeakSet[SourceCache]" = weakref.WeakSet()


@atexit.register
def _clear_caches_at_exit() -> None:
    for cache in list(_LIVE_CACHES):
        cache.clear()


def pose_change(a_T_b: np.ndarray, a_T_c: np.ndarray) -> tuple[float, float]:
    """(angle radians, translation metres) of the relative motion between two poses."""
    delta = invert_pose(a_T_b) @ a_T_c
    cos = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.arccos(cos)), float(np.linalg.norm(delta[:3, 3]))


def make_result(source_tree: NearestNeighbours, target: np.ndarray, target_T_source: np.ndarray,
                scale: float, start: float, *, converged: bool, iterations: int,
                trajectory: list[np.ndarray] | None = None, message: str = "",
                extras: dict | None = None, inlier_frac: float = INLIER_FRACTION) -> RegistrationResult:
    """A RegistrationResult with the shared scores of the pose: chamfer (mean target-to-source
    distance, metres), inlier RMSE and fitness over target points within ``inlier_frac`` (default
    INLIER_FRACTION) x ``scale`` of the source; ``start`` is the perf_counter() value at the start
    of ``register``."""
    if not np.all(np.isfinite(target_T_source)):
        raise RegistrationError("registration produced a non-finite pose; expected finite inputs and thresholds")
    chamfer, rmse, fitness = alignment_scores(source_tree, target, target_T_source, inlier_frac * scale)
    return RegistrationResult(
        target_T_source=target_T_source, converged=converged, iterations=iterations,
        chamfer_m=chamfer, inlier_rmse_m=rmse, fitness=fitness,
        time_s=time.perf_counter() - start, trajectory=trajectory, message=message,
        extras=dict(extras or {}),
    )
