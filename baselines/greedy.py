"""The greedy chamfer-descent agent: the registration MDP (:mod:`artpose.actions`) played greedily.

Each step scores all 12 primitive moves at the current magnitude with one batched chamfer
computation and takes the best one if it lowers the chamfer distance; when none does it takes
``stop``, which refines to the next finer magnitude; stop at the finest magnitude ends the
registration. No other optimiser is involved: the result is exactly a trajectory of the MDP's actions.

The default ``distance="field"`` scores the target-to-source chamfer through a lazily filled voxel
distance field of the source (:class:`baselines.distance_field.DistanceField`, the distance
transform of classical chamfer matching): coarse levels read a coarse grid, fine levels a finer one.
``distance="exact"`` uses KD-tree nearest neighbours (:class:`artpose.actions.ChamferScorer`), as
the environment's reward does.
"""
from __future__ import annotations

import time

import numpy as np

from artpose.actions import (
    CHAMFER_MODES, STOP, ChamferScorer, MagnitudeSchedule, RegistrationState, apply_action, candidate_poses,
    subsample,
)
from artpose.errors import ConfigError
from artpose.geometry import NearestNeighbours, invert_pose
from artpose.registration import RegistrationResult, check_clouds
from baselines._common import SourceCache, make_result, resolve_scale
from baselines.distance_field import DistanceField

__all__ = ["GreedyAgent", "FieldChamfer"]

DISTANCES = ("field", "exact")


class FieldChamfer:
    """Target-to-source chamfer (metres) of candidate poses read from a source distance field:
    ``scorer(poses (K, 4, 4)) -> (K,)``, ``scorer(pose (4, 4)) -> float``."""

    mode = "target-to-source"

    def __init__(self, field: DistanceField, target: np.ndarray):
        self.field = field
        self.target = np.asarray(target, dtype=float)

    def __call__(self, target_T_source: np.ndarray) -> np.ndarray | float:
        poses = np.asarray(target_T_source, dtype=float)
        source_T_target = invert_pose(poses.reshape(-1, 4, 4))
        moved = self.target[None] @ np.swapaxes(source_T_target[:, :3, :3], 1, 2) + source_T_target[:, None, :3, 3]
        scores = self.field(moved).mean(axis=-1)
        return float(scores[0]) if poses.ndim == 2 else scores


class GreedyAgent:
    """Local registrar (``needs_init = True``) descending the chamfer distance over the MDP's moves.

    schedule: coarse-to-fine step magnitudes (default :class:`MagnitudeSchedule`), scaled by ``scale``
        (object diagonal, metres; default the source's bounding-box diagonal).
    max_steps: action budget; running out gives ``converged=False``.
    chamfer_mode: ``target-to-source`` (default; minimal at the true pose for partial targets) or ``two-sided``.
    num_points: target points scored per candidate (seeded subsample), one number or one per level
        (coarse levels need few points, fine levels more for precision; default 256 on the coarse
        half of the levels, 1024 on the fine half); a step costs 12 x num_points distance lookups.
        When the count or field changes between levels the current pose is rescored, so every
        comparison is made with one scorer.
    max_source_points: source points in the KD-tree (a denser source makes the chamfer smoother).
    distance: ``field`` (default; distance-field chamfer, target-to-source only) or ``exact``
        (KD-tree nearest neighbours; always used for ``two-sided``).
    field_resolution: voxels per ``scale`` of the distance field, one per level (default 16 on the
        first two levels, 32 after); 0 scores that level with exact nearest neighbours. A source's
        fields are kept and reused by later calls.
    seed: seeds the subsampling, so the same inputs give the same pose.
    inlier_frac: inlier threshold of the reported fitness / RMSE, as a fraction of ``scale``.
    """

    needs_init = True

    def __init__(self, schedule: MagnitudeSchedule | None = None, max_steps: int = 400,
                 chamfer_mode: str = "target-to-source", num_points: int | tuple[int, ...] | None = None,
                 max_source_points: int = 4096, distance: str = "field",
                 field_resolution: tuple[float, ...] | None = None,
                 scale: float | None = None, seed: int = 0, inlier_frac: float = 0.02, name: str = "greedy"):
        if chamfer_mode not in CHAMFER_MODES:
            raise ConfigError(f"chamfer_mode: expected one of {CHAMFER_MODES}, got {chamfer_mode!r}")
        if distance not in DISTANCES:
            raise ConfigError(f"distance: expected one of {DISTANCES}, got {distance!r}")
        self.schedule = schedule or MagnitudeSchedule()
        levels = self.schedule.num_levels
        if num_points is None:  # default: 256 points on the coarse half of the levels, 1024 on the fine half
            counts = (256,) * (levels // 2) + (1024,) * (levels - levels // 2)
        elif np.isscalar(num_points):
            counts = (num_points,) * levels
        else:
            counts = tuple(num_points)
        if len(counts) != self.schedule.num_levels:
            raise ConfigError(f"num_points: expected one count or {self.schedule.num_levels} (one per level), got {len(counts)}")
        if max_steps < 1 or min(counts) < 3 or max_source_points < 3:
            raise ConfigError("GreedyAgent: expected max_steps >= 1, num_points >= 3 and max_source_points >= 3, "
                              f"got {max_steps}, {num_points}, {max_source_points}")
        self.max_steps = int(max_steps)
        self.chamfer_mode = chamfer_mode
        self.num_points = tuple(int(n) for n in counts)
        resolution = field_resolution or (16.0,) * min(2, levels) + (32.0,) * max(0, levels - 2)
        if len(resolution) != levels or not all(np.isfinite(r) and r >= 0 for r in resolution):
            raise ConfigError(f"field_resolution: expected {levels} values >= 0 (one per level), got {resolution}")
        self.field_resolution = tuple(float(r) for r in resolution)
        self.distance = distance if chamfer_mode == "target-to-source" else "exact"
        self.max_source_points = int(max_source_points)
        self.scale = scale
        self.seed = int(seed)
        self.inlier_frac = float(inlier_frac)
        self.name = name
        self._sources = SourceCache(self._prepare_source)

    def _prepare_source(self, source: np.ndarray) -> tuple[NearestNeighbours, dict]:
        """The source's KD-tree and its distance fields by (voxel, margin), filled lazily."""
        return NearestNeighbours(subsample(source, self.max_source_points, np.random.default_rng(self.seed))), {}

    def _scorer(self, tree: NearestNeighbours, fields: dict, target: np.ndarray, level: int, scale: float):
        if self.distance == "exact" or self.field_resolution[level] == 0:
            return ChamferScorer(tree, target, self.chamfer_mode)
        key = (scale / self.field_resolution[level], 0.15 * scale)
        if key not in fields:
            fields[key] = DistanceField(tree, *key)
        return FieldChamfer(fields[key], target)

    def register(self, source: np.ndarray, target: np.ndarray,
                 init: np.ndarray | None = None) -> RegistrationResult:
        start = time.perf_counter()
        source, target, init = check_clouds(source, target, min_points=3, init=init, needs_init=True)
        steps = self.schedule.scaled(resolve_scale(source, self.scale))
        tree, fields = self._sources.get(source)
        # nested seeded target subsamples, one per distinct per-level count
        order = np.random.default_rng(self.seed + 1).permutation(len(target))
        targets = {n: target[np.sort(order[:n])] for n in set(self.num_points)}
        pivot_source = source.mean(axis=0)

        def scorer_at(level: int):
            return self._scorer(tree, fields, targets[self.num_points[level]], level, steps.diagonal)

        state = RegistrationState(init, level=0, step=0)
        key = (self.num_points[0], self.field_resolution[0])
        scorer = scorer_at(0)
        current = float(scorer(init[None])[0])
        trajectory, actions, chamfers = [init], [], [current]
        while not state.done and state.step < self.max_steps:
            if (self.num_points[state.level], self.field_resolution[state.level]) != key:
                # another point count or field at this level: rescore the current pose with it
                key = (self.num_points[state.level], self.field_resolution[state.level])
                scorer = scorer_at(state.level)
                current = float(scorer(state.target_T_source[None])[0])
            # one batched chamfer for the 12 moves; the best one that lowers the chamfer wins
            scores = scorer(candidate_poses(state.target_T_source, state.level, steps, pivot_source))
            best = int(np.argmin(scores))
            action = best if scores[best] < current else STOP  # stop = refine the magnitude
            state = apply_action(state, action, steps, pivot_source)
            if action != STOP:
                current = float(scores[best])
                trajectory.append(state.target_T_source)
                chamfers.append(current)
            actions.append(action)

        converged = state.done
        message = "" if converged else f"step budget of {self.max_steps} actions spent at level {state.level}"
        return make_result(tree, target, state.target_T_source, steps.diagonal, start, converged=converged,
                           iterations=state.step, trajectory=trajectory, message=message,
                           extras={"actions": actions, "chamfer_per_move_m": chamfers, "final_level": state.level},
                           inlier_frac=self.inlier_frac)

    def __repr__(self) -> str:
        return (f"GreedyAgent(levels={self.schedule.num_levels}, max_steps={self.max_steps}, "
                f"chamfer_mode={self.chamfer_mode!r}, distance={self.distance!r}, num_points={self.num_points})")
