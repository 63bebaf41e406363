"""The one registration interface shared by every root-part method.

A :class:`Registrar` aligns ``source`` (model points, in the model part's own frame) to ``target``
(observed points, camera frame) and returns a :class:`RegistrationResult` whose ``target_T_source``
maps source coordinates into the camera frame. Local methods refine ``init``; global methods
(``needs_init = False``) find a pose from scratch, and :class:`GlobalThenLocal` chains the two.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from artpose.errors import RegistrationError
from artpose.geometry import NearestNeighbours, check_rigid

__all__ = ["RegistrationResult", "Registrar", "GlobalThenLocal", "check_clouds", "alignment_scores", "register_with_normals"]


@dataclass
class RegistrationResult:
    """Outcome of one registration.

    target_T_source: 4x4 pose of the source frame in the target (camera) frame.
    converged: False when the method stopped without meeting its criterion (the pose is then its
        last iterate, not a silent identity); ``message`` says why.
    iterations: iterations / steps taken.
    chamfer_m: mean distance (metres) from each target point to its nearest moved source point;
        lower is better.
    inlier_rmse_m: RMSE (metres) over target points within the inlier threshold; lower is better.
    fitness: fraction of target points within the inlier threshold; higher is better.
    time_s: wall-clock seconds spent in ``register``.
    trajectory: intermediate target_T_source poses, when the method has them.
    """

    target_T_source: np.ndarray
    converged: bool
    iterations: int
    chamfer_m: float
    inlier_rmse_m: float
    fitness: float
    time_s: float
    trajectory: list[np.ndarray] | None = None
    message: str = ""
    extras: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        return (f"RegistrationResult(converged={self.converged}, iterations={self.iterations}, "
                f"chamfer_m={self.chamfer_m:.5f}, inlier_rmse_m={self.inlier_rmse_m:.5f}, "
                f"fitness={self.fitness:.3f}, time_s={self.time_s:.4f}{', ' + self.message if self.message else ''})")


@runtime_checkable
class Registrar(Protocol):
    """Anything with ``register(source, target, init=None) -> RegistrationResult``. One that also
    takes the source points' unit normals, ``register(..., source_normals=)``, says so with a class
    attribute ``uses_source_normals = True`` (:func:`register_with_normals`)."""

    name: str
    needs_init: bool

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None) -> RegistrationResult: ...


def register_with_normals(registrar: Registrar, source: np.ndarray, target: np.ndarray,
                          init: np.ndarray | None = None, source_normals: np.ndarray | None = None) -> RegistrationResult:
    """``registrar.register(source, target, init)``, with ``source_normals`` (N, 3) passed on when
    given and the registrar takes them (``uses_source_normals``); other registrars never see them."""
    if source_normals is not None and getattr(registrar, "uses_source_normals", False):
        return registrar.register(source, target, init, source_normals=source_normals)
    return registrar.register(source, target, init)


def check_clouds(source: np.ndarray, target: np.ndarray, min_points: int = 3,
                 init: np.ndarray | None = None, needs_init: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate registration inputs; returns float64 copies. Raises RegistrationError."""
    out = []
    for name, cloud in (("source", source), ("target", target)):
        arr = np.asarray(cloud, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise RegistrationError(f"{name}: expected an (N, 3) point array, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise RegistrationError(f"{name}: expected finite coordinates, found NaN or inf")
        if len(arr) < min_points:
            raise RegistrationError(f"{name}: expected at least {min_points} points for this method, got {len(arr)}")
        out.append(arr)
    if init is None and needs_init:
        raise RegistrationError("init: this method refines a pose and expects an initial target_T_source")
    pose = None if init is None else check_rigid(init, "init")
    return out[0], out[1], pose


def alignment_scores(source_tree: NearestNeighbours, target: np.ndarray, target_T_source: np.ndarray,
                     inlier_threshold: float) -> tuple[float, float, float]:
    """(chamfer_m, inlier_rmse_m, fitness) of a pose: target points moved into the source frame
    and matched to their nearest source point."""
    source_T_target = np.linalg.inv(target_T_source)
    moved = target @ source_T_target[:3, :3].T + source_T_target[:3, 3]
    dist = source_tree.query(moved)[0]
    inliers = dist < inlier_threshold
    rmse = float(np.sqrt(np.mean(dist[inliers] ** 2))) if inliers.any() else float("inf")
    return float(dist.mean()), rmse, float(inliers.mean())


class GlobalThenLocal:
    """A global registrar's pose refined by a local one; iterations and times add up.

    Given an ``init`` as well (the refine protocol), the local stage also runs from the init and
    the refined pose with the lower ``chamfer_m`` wins, so a global stage fooled by a symmetric
    part cannot throw away a good initial guess. ``source_normals`` reach the stages that take them
    (:func:`register_with_normals`), so a learned local stage gets the mesh normals it was trained with.
    """

    needs_init = False

    def __init__(self, global_registrar: Registrar, local_registrar: Registrar):
        self.global_registrar = global_registrar
        self.local_registrar = local_registrar
        self.name = f"{global_registrar.name}+{local_registrar.name}"

    @property
    def uses_source_normals(self) -> bool:
        return any(getattr(r, "uses_source_normals", False) for r in (self.global_registrar, self.local_registrar))

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None, source_normals: np.ndarray | None = None) -> RegistrationResult:
        start = time.perf_counter()
        coarse = register_with_normals(self.global_registrar, source, target, init, source_normals)
        fine = register_with_normals(self.local_registrar, source, target, coarse.target_T_source, source_normals)
        fine.iterations += coarse.iterations
        fine.trajectory = [coarse.target_T_source] + (fine.trajectory or [])
        if not coarse.converged:
            fine.message = f"global stage: {coarse.message}; " + fine.message
        fine.extras["start"] = "global"
        if init is not None:
            from_init = register_with_normals(self.local_registrar, source, target, init, source_normals)
            if from_init.chamfer_m <= fine.chamfer_m:
                from_init.iterations += fine.iterations
                from_init.extras["start"] = "init"
                from_init.extras["global_chamfer_m"] = fine.chamfer_m
                fine = from_init
        fine.time_s = time.perf_counter() - start
        return fine

    def __repr__(self) -> str:
        return f"GlobalThenLocal({self.global_registrar!r}, {self.local_registrar!r})"
