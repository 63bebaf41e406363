"""KISS-ICP's pairwise registration (point-to-point, Geman-McClure kernel, voxel hash map): a local
Registrar.

KISS-ICP aligns a *frame* of points to a ``VoxelHashMap`` and returns map_T_frame (its initial guess
is map_T_frame too; the points are moved by it before the first iteration). By default the map holds
the full model part (built once per source and voxel size, cached) and the frame is the observed
cloud, so the pose found is source_T_target and is inverted; ``direction="source-to-target"`` maps
the observation instead (a new map each call).

The map finds a point's neighbour only in the 3x3x3 voxels around it, so a correspondence can reach
about one voxel: each stage's ``max_correspondence_distance`` is its voxel size, and the voxel
shrinks over the stages (fractions of the object scale). The kernel scale is a third of it, as in
KISS-ICP's odometry (max distance = 3 sigma, kernel = sigma / 3 of the adaptive threshold).
"""
from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from kiss_icp.voxelization import voxel_down_sample

from artpose.errors import ConfigError
from artpose.geometry import NearestNeighbours, invert_pose
from artpose.registration import RegistrationResult, check_clouds
from baselines._common import SourceCache, make_result, pose_change, resolve_scale

__all__ = ["KissStage", "KissICPRegistrar"]

log = logging.getLogger(__name__)

DIRECTIONS = ("target-to-source", "source-to-target")


@dataclass(frozen=True)
class KissStage:
    """One stage: a voxel map of ``voxel_size`` (fraction of the scale), at most ``max_iterations``."""

    voxel_size: float
    max_iterations: int


DEFAULT_STAGES = (KissStage(0.15, 20), KissStage(0.06, 20), KissStage(0.03, 20), KissStage(0.015, 20))


def _voxel_map(points: np.ndarray, voxel_size: float, scale: float, max_points_per_voxel: int) -> VoxelHashMap:
    # max_distance only prunes points far from a moving sensor; nothing here is far
    voxel_map = VoxelHashMap(voxel_size=voxel_size, max_distance=1e3 * scale, max_points_per_voxel=max_points_per_voxel)
    voxel_map.add_points(points)
    return voxel_map


@dataclass
class _Prepared:
    tree: NearestNeighbours
    scale: float
    maps: list[VoxelHashMap] | None  # one per stage (target-to-source only)


class KissICPRegistrar:
    """Local refinement of ``init`` with KISS-ICP's Registration.

    scale: object size in metres; None derives it from the source cloud.
    stages: KissStage sequence with decreasing voxel sizes; ``max_iterations`` caps the total.
    chunk: KISS-ICP iterations per call (the trajectory's resolution); KISS-ICP's own convergence
        test is off so counts are exact; a chunk moving the pose less than ``tolerance_deg`` and
        ``tolerance`` (fraction of the scale) ends a stage.
    max_points_per_voxel: points kept per map voxel.
    """

    needs_init = True

    def __init__(self, *, scale: float | None = None, stages: Sequence[KissStage] = DEFAULT_STAGES,
                 max_iterations: int | None = None, chunk: int = 2, max_points_per_voxel: int = 10,
                 tolerance_deg: float = 0.1, tolerance: float = 1e-3, max_threads: int = 1,
                 frame_voxel: float = 1.0, direction: str = "target-to-source", name: str = "kiss-icp"):
        stages = tuple(stages)
        if not stages or any(s.voxel_size <= 0 or s.max_iterations < 1 for s in stages):
            raise ConfigError(f"stages: expected at least one stage with positive voxel size and iterations, got {stages}")
        if max_iterations is not None and max_iterations < 1:
            raise ConfigError(f"max_iterations: expected at least 1, got {max_iterations}")
        if chunk < 1 or max_points_per_voxel < 1:
            raise ConfigError(f"chunk and max_points_per_voxel: expected >= 1, got {chunk}, {max_points_per_voxel}")
        if direction not in DIRECTIONS:
            raise ConfigError(f"direction: expected one of {DIRECTIONS}, got {direction!r}")
        self.scale = scale
        self.stages = stages
        self.max_iterations = max_iterations or sum(s.max_iterations for s in stages)
        self.chunk = chunk
        self.max_points_per_voxel = max_points_per_voxel
        self.tolerance_rad = np.radians(tolerance_deg)
        self.tolerance = tolerance
        self.direction = direction
        self.frame_voxel = frame_voxel
        self.name = name
        self.min_points = 6
        # convergence criterion 0: KISS-ICP runs exactly max_num_iterations per call
        self._registration = Registration(max_num_iterations=chunk, convergence_criterion=0.0,
                                          max_num_threads=max_threads)
        self._cache = SourceCache(self._prepare)

    def _prepare(self, source: np.ndarray) -> _Prepared:
        scale = resolve_scale(source, self.scale)
        maps = None
        if self.direction == "target-to-source":
            maps = [_voxel_map(source, s.voxel_size * scale, scale, self.max_points_per_voxel) for s in self.stages]
        return _Prepared(NearestNeighbours(source), scale, maps)

    @staticmethod
    def _has_correspondences(tree: NearestNeighbours, target: np.ndarray, target_T_source: np.ndarray,
                             distance: float) -> bool:
        source_T_target = invert_pose(target_T_source)
        dist = tree.query(target @ source_T_target[:3, :3].T + source_T_target[:3, 3])[0]
        return bool(np.any(dist < distance))

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None) -> RegistrationResult:
        start = time.perf_counter()
        source, target, target_T_source = check_clouds(source, target, self.min_points, init, needs_init=True)
        prepared = self._cache.get(source)
        scale = prepared.scale
        if self.direction == "target-to-source":
            frame, maps, pose = target, prepared.maps, invert_pose(target_T_source)
        else:
            frame, pose = source, target_T_source
            maps = [_voxel_map(target, s.voxel_size * scale, scale, self.max_points_per_voxel) for s in self.stages]

        def as_target_T_source(p: np.ndarray) -> np.ndarray:
            return invert_pose(p) if self.direction == "target-to-source" else p.copy()

        trajectory = [as_target_T_source(pose)]
        iterations, stage_done, message = 0, False, ""
        for index, (stage, voxel_map) in enumerate(zip(self.stages, maps)):
            distance = stage.voxel_size * scale
            # as KISS-ICP's odometry: the frame is thinned on a grid tied to the map's voxel
            stage_frame = voxel_down_sample(frame, self.frame_voxel * distance) if self.frame_voxel > 0 else frame
            stage_iterations, stage_done = 0, False
            while stage_iterations < stage.max_iterations and iterations < self.max_iterations:
                n = min(self.chunk, stage.max_iterations - stage_iterations, self.max_iterations - iterations)
                registration = self._registration if n == self.chunk else Registration(n, 0.0, 1)
                new_pose = registration.align_points_to_map(stage_frame, voxel_map, pose, distance, distance / 3.0)
                if not np.all(np.isfinite(new_pose)):
                    message = f"KISS-ICP returned a non-finite pose at stage {index} (degenerate correspondences)"
                    break
                angle, shift = pose_change(pose, new_pose)
                # KISS-ICP returns its guess unchanged when no point found a neighbour
                if angle < 1e-10 and shift < 1e-10 * scale and not self._has_correspondences(
                        prepared.tree, target, as_target_T_source(pose), distance):
                    message = (f"no correspondences within {distance:.4g} m at stage {index} "
                               "(initial pose too far?)")
                    break
                iterations += n
                stage_iterations += n
                pose = np.asarray(new_pose, dtype=float)
                trajectory.append(as_target_T_source(pose))
                if angle < self.tolerance_rad and shift < self.tolerance * scale:
                    stage_done = True
                    break
            if message:
                break
            if not stage_done and iterations >= self.max_iterations:
                message = (f"iteration budget ({self.max_iterations}) spent at stage {index} "
                           f"(voxel {distance:.4g} m) before the pose settled")
                break
        converged = stage_done and not message and index == len(self.stages) - 1
        if not converged and not message:
            message = f"last stage did not settle within {self.stages[-1].max_iterations} iterations"
        if message:
            log.debug("%s: %s", self.name, message)
        return make_result(prepared.tree, target, as_target_T_source(pose), scale, start,
                           converged=converged, iterations=iterations, trajectory=trajectory,
                           message=message, extras={"scale_m": scale})

    def __repr__(self) -> str:
        return (f"KissICPRegistrar(scale={self.scale}, stages={[(s.voxel_size, s.max_iterations) for s in self.stages]}, "
                f"direction={self.direction!r})")
