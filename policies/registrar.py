"""ReaperRegistrar: the learned policy as a root-part :class:`~artpose.registration.Registrar`.

It acts in the MDP core (:mod:`artpose.actions`) with the same actions and magnitudes as the
environment and the greedy agent: each step the network picks one rotation and one translation
primitive (or none); both none is stop = refine, and stop at the finest level ends the episode.
No chamfer is scored per step; the final pose's chamfer / fitness are computed once for the result.
"""
from __future__ import annotations

import time
import zlib
from pathlib import Path

import numpy as np
import torch

from artpose.actions import ChamferScorer, MagnitudeSchedule
from artpose.errors import CheckpointError, ConfigError, RegistrationError
from artpose.geometry import NearestNeighbours, bounding_box_diagonal, project_to_rigid
from artpose.options import check_number
from artpose.registration import RegistrationResult, alignment_scores, check_clouds
from policies.checkpoint import DEFAULT_CHECKPOINT, POINT_CLOUD_CHECKPOINT, load_policy
from policies.config import SOURCE_EMBEDDINGS
from policies.context import ContextOptions, dense_copy, make_context
from policies.polish import polish_pose
from policies.problems import Problem
from policies.rollout import RolloutSettings, run_episodes
from policies.inference import GreedyStep

__all__ = ["ReaperRegistrar", "mean_pose"]

_DENSE_SOURCES: dict[tuple, tuple[np.ndarray, np.ndarray | None, tuple]] = {}
"""(source, normals, dense copy) of :meth:`ReaperRegistrar._dense_source`, oldest first."""


def mean_pose(poses: list[np.ndarray]) -> np.ndarray:
    """Mean of rigid poses: the rotation nearest the mean rotation matrix (chordal L2 mean, by SVD)
    and the mean translation."""
    return project_to_rigid(np.asarray(poses, dtype=float).mean(axis=0))


class ReaperRegistrar:
    """Local registrar (``needs_init = True``) driven by a trained ReAPER policy.

    checkpoint: a checkpoint path (default: the shipped ``policies/checkpoints/reaper-default.pt``).
    max_steps: policy-step budget (each step = up to one rotation and one translation primitive);
        default the checkpoint's training budget. Running out gives ``converged=False``.
    num_points: points per cloud given to the network (default the checkpoint's).
    scale: object size in metres for input normalisation and step sizes (default: the source's
        bounding-box diagonal, as in training).
    seed: seeds the point subsampling, so the same inputs give the same pose.
    threads: torch threads during ``register`` (1 suits this small network best).
    level_budget: moves per level before the agent refines itself (default the checkpoint config's;
        0 = refine only when the network says none twice).
    inlier_frac: inlier threshold of the reported fitness / RMSE, as a fraction of ``scale``.
    residual_points: target points of the residual branch (point-to-plane residuals and the
        Gauss-Newton row) when more than num_points; default (None) the checkpoint's training value
        (the shipped one: 512); 0 = num_points, faster but less accurate.
    ensemble: episodes run side by side (one batched network call per step), each on its own
        subsample of the source and target (seeds ``seed``, ``seed + 1``, ...). The result is the
        hypothesis of lowest target-to-source chamfer (all given points) among the K final poses
        and their mean pose (chordal L2 mean of the rotations, mean translation). 1 = one episode,
        the policy's own answer; more are more accurate and take longer.
    point_cloud_checkpoint: the policy of calls without ``source_normals`` when the main one was
        trained with mesh normals. "auto" (default): the shipped ``reaper-pca.pt`` (trained with
        PCA normals) when ``checkpoint`` is the shipped default, otherwise none; None: the main
        policy with PCA normals, which it was not trained with.
    levels: magnitude levels an episode runs, the first ones of the MDP's schedule (default: all 8,
        down to 0.125 deg / 0.025 % steps); stop at the last one ends it. Fewer end at a coarser
        step: faster and less accurate.
    dense_points: source points (at most: a seeded subsample of the given source) of the residual
        branch's dense copy, whose points and normals give the point-to-plane residuals. The
        denser, the less biased those residuals: give the registrar 8192 source points (the
        ``reaper*`` methods do).
    source_embedding: "current" (the paper's state): the encoder embeds the source at its current
        pose every step; "initial": once, at the initial pose, like the target, so that only the
        residual branch sees the pose change (one encoder call per episode instead of one per
        step). Default: the checkpoint's training value (the shipped one: "current").
    polish: after the episode, at most this many point-to-plane Gauss-Newton iterations refine the
        pose (:func:`policies.polish.polish_pose`: the residual branch's target points matched to
        the nearest dense source points and their normals, Cauchy weights of scale ``polish_sigma``
        x the source diagonal; it stops early once a step is below 1e-4 rad / 1e-4 diagonal).
        0 (default): the policy's own pose, the paper's method. With a polish the policy need only
        close the coarse part of the error (``policies.methods.FAST``: four levels, two moves each,
        the source embedded once, three iterations).
    polish_sigma: scale of the polish's robust weights, a fraction of the source diagonal.
    """

    needs_init = True
    uses_source_normals = True
    """the Estimator passes the root samples' mesh normals (``register(..., source_normals=)``)."""

    def __init__(self, checkpoint: str | Path | None = None, max_steps: int | None = None,
                 num_points: int | None = None, scale: float | None = None, seed: int = 0, threads: int = 1,
                 inlier_frac: float = 0.02, level_budget: int | None = None, name: str = "reaper",
                 residual_points: int | None = None, ensemble: int = 1,
                 dense_points: int = 8192, point_cloud_checkpoint: str | Path | None = "auto",
                 levels: int | None = None, source_embedding: str | None = None, polish: int = 0,
                 polish_sigma: float = 0.005):
        loaded = load_policy(checkpoint)
        self.policy, self.config = loaded.policy, loaded.config
        self.checkpoint = checkpoint
        self.max_steps = int(self.config.max_steps if max_steps is None else max_steps)
        self.num_points = int(self.config.num_points if num_points is None else num_points)
        if self.max_steps < 1 or self.num_points <= max(self.config.sa_npoints):
            raise ConfigError(f"ReaperRegistrar: expected max_steps >= 1 and num_points > {max(self.config.sa_npoints)}, "
                              f"got {self.max_steps}, {self.num_points}")
        self.scale, self.seed, self.threads = scale, int(seed), int(threads)
        self.level_budget = int(self.config.level_budget if level_budget is None else level_budget)
        if self.seed < 0 or self.threads < 1 or self.level_budget < 0:
            raise ConfigError(f"ReaperRegistrar: expected seed >= 0, threads >= 1 and level_budget >= 0, "
                              f"got {seed}, {threads}, {self.level_budget}")
        self.inlier_frac = float(inlier_frac)
        self.residual_points = int(self.config.residual_points if residual_points is None else residual_points)
        self.ensemble = int(ensemble)
        if self.ensemble < 1:
            raise ConfigError(f"ReaperRegistrar: expected ensemble >= 1 episodes, got {ensemble}")
        self.dense_points = int(dense_points)
        if self.dense_points < 16:
            raise ConfigError(f"ReaperRegistrar: expected dense_points >= 16, got {dense_points}")
        full = MagnitudeSchedule()
        most = min(self.config.num_levels, full.num_levels)
        if levels is None:
            levels = most
        if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or not 1 <= levels <= most:
            raise ConfigError(f"ReaperRegistrar: expected levels, the first magnitude levels an episode runs, "
                              f"an integer in [1, {most}], got {levels!r}")
        self.levels = int(levels)
        self.schedule = MagnitudeSchedule(full.rotation_deg[:self.levels], full.translation_frac[:self.levels])
        if source_embedding is None:
            source_embedding = self.config.source_embedding
        if source_embedding not in SOURCE_EMBEDDINGS:
            raise ConfigError(f"ReaperRegistrar: source_embedding: expected one of {', '.join(SOURCE_EMBEDDINGS)}, "
                              f"got {source_embedding!r}")
        self.source_embedding = source_embedding
        check_number("polish", polish, integer=True, low=0)  # the most Gauss-Newton iterations after the episode
        check_number("polish_sigma", polish_sigma, low=0, op=">")  # a fraction of the source diagonal
        self.polish, self.polish_sigma = int(polish), float(polish_sigma)
        self.name = name
        self._step = GreedyStep(self.policy)
        if point_cloud_checkpoint == "auto":
            shipped = checkpoint is None or Path(checkpoint).resolve() == DEFAULT_CHECKPOINT
            point_cloud_checkpoint = POINT_CLOUD_CHECKPOINT if shipped else None
        self._point_cloud_args = None  # (checkpoint, options) of the bare-point-cloud registrar, made on first use
        if point_cloud_checkpoint is not None and self.config.normals == "mesh":
            if not Path(point_cloud_checkpoint).is_file():
                raise CheckpointError(f"point_cloud_checkpoint: expected a ReAPER checkpoint file, got {point_cloud_checkpoint}")
            self._point_cloud_args = (point_cloud_checkpoint, dict(
                max_steps=max_steps, num_points=num_points, scale=scale, seed=seed, threads=threads,
                inlier_frac=inlier_frac, level_budget=level_budget, name=name, residual_points=residual_points,
                ensemble=ensemble, dense_points=dense_points, point_cloud_checkpoint=None, levels=levels,
                source_embedding=source_embedding, polish=polish, polish_sigma=polish_sigma))
        self._point_cloud: ReaperRegistrar | None = None

    def _dense_source(self, source: np.ndarray, normals: np.ndarray | None = None):
        """(KD-tree, normals) of the residual branch's dense source (:func:`policies.context.dense_copy`):
        the given ``normals``' rows, or PCA normals computed as they are read. Shared by every
        registrar of the process (by source and normals bytes, subsample size and seed; the last
        16 sources), so later registrations of the same model's samples, e.g. one
        ``artpose.estimate`` call per observation, skip the tree and reuse the normals computed so far."""
        def crc(a):
            return None if a is None else zlib.crc32(np.ascontiguousarray(a).view(np.uint8))

        key = (source.shape, crc(source), crc(normals), self.dense_points, self.seed)
        hit = _DENSE_SOURCES.get(key)
        if hit is None or not np.array_equal(hit[0], source) or (normals is not None and not np.array_equal(hit[1], normals)):
            dense = dense_copy(source, self.dense_points, np.random.default_rng(self.seed), normals)
            _DENSE_SOURCES.pop(key, None)
            _DENSE_SOURCES[key] = hit = (source.copy(), None if normals is None else normals.copy(), dense)
            while len(_DENSE_SOURCES) > 16:
                _DENSE_SOURCES.pop(next(iter(_DENSE_SOURCES)))
        return hit[2]

    def _check_normals(self, source: np.ndarray, normals) -> np.ndarray | None:
        """The given source normals if this policy takes them (config ``normals="mesh"``), else None."""
        if normals is None or self.config.normals != "mesh":
            return None
        normals = np.asarray(normals, dtype=float)
        if normals.shape != source.shape or not np.all(np.isfinite(normals)):
            raise RegistrationError(f"source_normals: expected finite normals of shape {source.shape} (one per "
                                    f"source point), got shape {normals.shape}")
        squared = np.einsum("ij,ij->i", normals, normals)  # |n| within 1e-3 of 1, tested on |n|^2
        if np.any((squared < (1.0 - 1e-3) ** 2) | (squared > (1.0 + 1e-3) ** 2)):
            length = np.sqrt(squared)
            raise RegistrationError("source_normals: expected unit vectors, found lengths from "
                                    f"{length.min():.3g} to {length.max():.3g}")
        return normals

    def register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None,
                 source_normals: np.ndarray | None = None) -> RegistrationResult:
        """``source_normals`` (N, 3): unit normals of the source points (the mesh triangles' ones),
        used by a policy trained with them (config ``normals="mesh"``). Without them the
        ``point_cloud_checkpoint`` registers, or else the residual branch estimates PCA normals."""
        if source_normals is None and self._point_cloud_args is not None:
            if self._point_cloud is None:
                path, options = self._point_cloud_args
                self._point_cloud = ReaperRegistrar(path, **options)
            return self._point_cloud.register(source, target, init)
        start = time.perf_counter()
        source, target, init = check_clouds(source, target, min_points=3, init=init, needs_init=True)
        normals = self._check_normals(source, source_normals)
        diagonal = float(self.scale) if self.scale else max(bounding_box_diagonal(source), 1e-9)
        problem = Problem(source, target, None, diagonal=diagonal)
        dense = self._dense_source(source, normals)
        options = ContextOptions(schedule=self.schedule, residual_points=self.residual_points)
        contexts = [make_context(problem, self.num_points, np.random.default_rng(self.seed + k), options, dense)
                    for k in range(self.ensemble)]
        threads = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            settings = RolloutSettings(self.max_steps, keep_trajectories=True, level_budget=self.level_budget,
                                       source_embedding=self.source_embedding)
            episode = run_episodes(self.policy, contexts, [init] * self.ensemble, settings, step_fn=self._step)
        finally:
            torch.set_num_threads(threads)
        finals = episode.final
        pose, extras = finals[0].target_T_source, {"final_level": finals[0].level, "mdp_actions": finals[0].step}
        if self.ensemble > 1:
            members = [f.target_T_source for f in finals]
            candidates = np.stack([*members, mean_pose(members)])
            scores = ChamferScorer(source, target)(candidates)
            chosen = int(np.argmin(scores))
            pose = candidates[chosen]
            extras.update({"episode_poses": members, "hypothesis_chamfers": scores.tolist(),
                           "chosen": "mean" if chosen == len(members) else f"episode {chosen}"})
        if self.polish:
            pose, extras["polish_iterations"] = polish_pose(contexts[0], pose, self.polish, self.polish_sigma)
        chamfer, rmse, fitness = alignment_scores(NearestNeighbours(contexts[0].net_source), target, pose,
                                                  self.inlier_frac * diagonal)
        undone = [k for k, f in enumerate(finals) if not f.done]
        message = (f"step budget of {self.max_steps} policy steps spent at level "
                   f"{', '.join(str(finals[k].level) for k in undone)}" if undone else "")
        trajectory = episode.trajectories[0] + ([pose] if self.ensemble > 1 or self.polish else [])
        return RegistrationResult(pose, not undone, max(episode.steps_taken), chamfer, rmse, fitness,
                                  time.perf_counter() - start, trajectory, message, extras)

    def __repr__(self) -> str:
        return (f"ReaperRegistrar(encoder={self.config.encoder!r}, max_steps={self.max_steps}, "
                f"num_points={self.num_points}, levels={self.levels}, ensemble={self.ensemble}, "
                f"source_embedding={self.source_embedding!r}, polish={self.polish}, checkpoint={str(self.checkpoint or 'default')!r}, "
                f"normals={self.config.normals!r})")
