"""Registration problems and batched episodes of the policy in the MDP core (:mod:`artpose.actions`).

A *problem* is one root-part registration: model points in the part frame, observed points in the
camera frame, and (for training) the true target_T_source. An episode starts from an initial pose
and, at every step, applies the rotation primitive and the translation primitive the policy chose
(both "none" = the MDP's stop, which refines the magnitude level and, at the finest level, ends the
episode). Episodes run in batches: one network call per step for all of them, with the source's
sampling/grouping indices and the target's embedding computed once per episode.

The expert (training only) knows the true pose: for each head it labels the primitive whose
candidate pose is nearest the truth (``pose_distance``, mean point displacement), or "none" when
no primitive of that kind gets closer.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from artpose.actions import (STOP, ChamferScorer, MagnitudeSchedule, RegistrationState, StepSizes, apply_action,
                             candidate_poses, pose_distance, subsample, subsample_rows)
from artpose.geometry import bounding_box_diagonal, rotvec_to_matrix
from policies.config import SOURCE_EMBEDDINGS
from policies.heads import NONE
from policies.model import PolicyOutput, ReaperPolicy

__all__ = ["Problem", "EpisodeContext", "make_context", "training_context", "expert_labels", "expert_soft_labels", "StepRecord", "EpisodeResult",
           "run_episodes", "moved_sources", "gauss_newton_step", "polish_pose", "attach_encoder_indices", "step_state", "residual_inputs", "estimate_normals", "dense_copy", "LazyNormals", "problems_from_split", "perturbed_inits", "pose_errors"]


@dataclass
class Problem:
    """One root-part registration. ``diagonal`` (metres, the source's bounding-box diagonal) scales
    the network's inputs and the step sizes; ``object_diagonal`` (metres, the whole object's) scales
    training perturbations and reported translation errors, as the refine protocol does."""

    source: np.ndarray
    target: np.ndarray
    target_T_source: np.ndarray | None = None
    diagonal: float = 0.0
    object_diagonal: float = 0.0
    name: str = ""
    category: str = ""
    source_normals: np.ndarray | None = None
    """unit normals (N, 3) of the source points (their mesh triangles'), or None."""

    def __post_init__(self) -> None:
        if not self.diagonal:
            self.diagonal = max(bounding_box_diagonal(self.source), 1e-6)
        if not self.object_diagonal:
            self.object_diagonal = self.diagonal


@dataclass
class EpisodeContext:
    """Per-episode fixed inputs: the network's point subsets (source in its frame, target
    normalised), the step sizes, the rotation pivot, the residual branch's dense source (KD-tree
    and normals, source frame) and, for RL, the chamfer scorer."""

    problem: Problem
    steps: StepSizes
    pivot_source: np.ndarray
    net_source: np.ndarray
    net_target: np.ndarray
    centre: np.ndarray
    dense_tree: cKDTree
    dense_normals: "LazyNormals | np.ndarray"
    scorer: ChamferScorer | None = None
    source_idx: list | None = None
    """the encoder's sampling/grouping indices of net_source (batch of 1), set by the first episode."""
    target_idx: list | None = None
    residual_target: np.ndarray | None = None
    """normalised target points of the residual branch when it uses more than the encoder's
    (``residual_points`` of :func:`make_context`); None = net_target."""
    chamfer_expert_from: int | None = None
    """levels from which the expert labels by chamfer instead of by the true pose (None: never)."""
    plane_points: np.ndarray | None = None
    """source-frame points (near the observation at the true pose) and their normals, (M, 2, 3):
    the 'plane' truth expert measures only their displacement along the normals."""
    residual_target_cam: tuple[np.ndarray, np.ndarray] | None = None
    """the residual branch's target points, normalised (float64) and in the camera frame (metres),
    cached by :func:`residual_inputs`."""
    residual_geometry: tuple | None = None
    """(pose, its nearest-neighbour geometry) of the last :func:`residual_inputs` call, for reuse at the same pose."""
    initial_pose: np.ndarray | None = None
    """target_T_source the episode started from (set with ``source_idx``): where the source is
    embedded when it is embedded once (``source_embedding="initial"``)."""


class LazyNormals:
    """Unit normals (unoriented) of a KD-tree's points from the PCA of their k nearest neighbours,
    each computed the first time it is read: ``normals[idx]`` equals the same rows of computing
    them all at once (:meth:`all`). An episode reads the normals of the source points nearest the
    observation only (about a fifth of a 4096-point source), so most are never computed."""

    def __init__(self, tree: cKDTree, k: int = 12):
        self.tree, self.k = tree, min(int(k), tree.n)
        self._normals = np.zeros((tree.n, 3))
        self._known = np.zeros(tree.n, dtype=bool)

    def __len__(self) -> int:
        return self.tree.n

    def __getitem__(self, idx) -> np.ndarray:
        idx = np.asarray(idx)
        unknown = ~self._known[idx]
        if unknown.any():
            self._compute(np.unique(idx[unknown]))
        return self._normals[idx]

    def _compute(self, rows: np.ndarray) -> None:
        points = self.tree.data
        _, nbr = self.tree.query(points[rows], k=self.k)
        nbrs = points[nbr] - points[nbr].mean(axis=1, keepdims=True)
        _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nbrs, nbrs))
        self._normals[rows] = vecs[:, :, 0]
        self._known[rows] = True

    def all(self) -> np.ndarray:
        """(N, 3) normals of every point."""
        return self[np.arange(self.tree.n)]


def _dense_tree(points: np.ndarray) -> cKDTree:
    """The residual branch's KD-tree: sliding-midpoint splits, nodes not shrunk to their points'
    boxes (``compact_nodes=False``): the same nearest neighbours, built in about 0.85x the time
    and queried in the same time on 8192 surface samples."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def estimate_normals(points: np.ndarray, k: int = 12) -> tuple[cKDTree, LazyNormals]:
    """A KD-tree over ``points`` and their unit normals (unoriented) from the PCA of k neighbours,
    computed on first read (:class:`LazyNormals`)."""
    tree = _dense_tree(points)
    return tree, LazyNormals(tree, k)


def dense_copy(source: np.ndarray, n: int, rng: np.random.Generator,
               normals: np.ndarray | None = None) -> tuple[cKDTree, "LazyNormals | np.ndarray"]:
    """The residual branch's dense copy of ``source``: at most ``n`` of its points (drawn by ``rng``
    as :func:`artpose.actions.subsample` draws them), in a KD-tree, with their given ``normals``
    (N, 3), or PCA normals (:func:`estimate_normals`) when None."""
    rows = subsample_rows(len(source), n, rng)
    if normals is None:
        return estimate_normals(source[rows])
    return _dense_tree(source[rows]), np.asarray(normals, dtype=float)[rows]


def make_context(problem: Problem, num_points: int, rng: np.random.Generator,
                 schedule: MagnitudeSchedule = MagnitudeSchedule(), with_scorer: bool = False,
                 scorer_points: int = 512, dense_points: int = 1024,
                 dense: tuple[cKDTree, np.ndarray] | None = None, residual_points: int = 0,
                 chamfer_expert_from: int | None = None, plane_expert: bool = False,
                 mesh_normals: bool = False) -> EpisodeContext:
    """``dense`` (tree, normals) of the problem's source may be passed in to reuse it; otherwise it
    is made here, with the problem's ``source_normals`` when ``mesh_normals`` (and it has them).
    ``chamfer_expert_from``: the expert labels by chamfer from this level on (adds the scorer).
    ``residual_points`` > num_points: the residual branch uses that many target points (repeated
    when the target has fewer) instead of the encoder's; drawn last, so other draws do not change."""
    source = subsample(problem.source, num_points, rng, replace_if_short=True)
    target = subsample(problem.target, num_points, rng, replace_if_short=True)
    centre = problem.target.mean(axis=0)
    net_target = ((target - centre) / problem.diagonal).astype(np.float32)
    if dense is None:
        dense = dense_copy(problem.source, dense_points, rng, problem.source_normals if mesh_normals else None)
    scorer = None
    if with_scorer or chamfer_expert_from is not None:
        scorer = ChamferScorer(subsample(problem.source, scorer_points, rng), subsample(problem.target, scorer_points, rng))
    residual_target = None
    if residual_points > num_points:
        residual_target = subsample(problem.target, residual_points, rng, replace_if_short=True)
        residual_target = ((residual_target - centre) / problem.diagonal).astype(np.float32)
    plane_points = None
    if plane_expert and problem.target_T_source is not None:
        true = problem.target_T_source
        near, _ = cKDTree(problem.target).query(source @ true[:3, :3].T + true[:3, 3])
        visible = near < 0.02 * problem.diagonal
        if visible.sum() < 8:
            visible[:] = True
        _, nearest = dense[0].query(source[visible])
        plane_points = np.stack([source[visible], dense[1][nearest]], axis=1)
    return EpisodeContext(problem, schedule.scaled(problem.diagonal), problem.source.mean(axis=0), source, net_target,
                          centre, dense[0], dense[1], scorer, residual_target=residual_target,
                          chamfer_expert_from=chamfer_expert_from, plane_points=plane_points)


def training_context(problem: Problem, config, rng: np.random.Generator, experts: bool = True,
                     **options) -> EpisodeContext:
    """:func:`make_context` with a training config's (:class:`policies.config.ReaperConfig`)
    context options: its points, residual-branch sizes and normals, and with ``experts`` what its
    expert needs (the chamfer scorer from ``chamfer_expert_from``, the plane expert's points).
    ``options``: more make_context arguments (``with_scorer`` for PPO's rewards)."""
    if experts:
        options.update(chamfer_expert_from=config.chamfer_expert_from, plane_expert=config.expert == "plane")
    return make_context(problem, config.num_points, rng, residual_points=config.residual_points,
                        dense_points=config.dense_points, mesh_normals=config.normals == "mesh", **options)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays: the same arithmetic as np.cross without its axis handling."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def _residual_targets(ctx: EpisodeContext) -> tuple[np.ndarray, np.ndarray]:
    """The residual branch's target points: normalised (the float32 values, held as float64 so that
    the arithmetic with float64 arrays skips a conversion per step) and in the camera frame (metres,
    float64); both computed once per episode and kept in ``ctx.residual_target_cam``."""
    if ctx.residual_target_cam is None:
        net_target = (ctx.net_target if ctx.residual_target is None else ctx.residual_target).astype(float)
        ctx.residual_target_cam = (net_target, net_target * ctx.problem.diagonal + ctx.centre)
    return ctx.residual_target_cam


def _rows(normals: "LazyNormals | np.ndarray", idx: np.ndarray) -> np.ndarray:
    """``normals[idx]``; an array's rows by ``np.take`` (the same rows, in under half the time of fancy indexing)."""
    return np.take(normals, idx, axis=0) if isinstance(normals, np.ndarray) else normals[idx]


def _residual_geometry(ctx: EpisodeContext, pose: np.ndarray) -> tuple:
    """The pose-dependent part of :func:`residual_inputs`: the nearest dense source point of every
    residual target point and what follows from it alone. Cached in ``ctx`` for the last pose, so a
    stop step (pose unchanged, only the level moves on) skips the KD-tree query."""
    cached = ctx.residual_geometry
    if cached is not None and np.array_equal(cached[0], pose):
        return cached[1]
    rotation, translation = pose[:3, :3], pose[:3, 3]
    diag = ctx.problem.diagonal
    net_target, target_cam = _residual_targets(ctx)
    target_src = (target_cam - translation) @ rotation  # into the source frame
    dist, nearest = ctx.dense_tree.query(target_src)
    normals = _rows(ctx.dense_normals, nearest) @ rotation.T  # camera frame
    matched = ((np.take(ctx.dense_tree.data, nearest, axis=0) @ rotation.T + translation) - ctx.centre) / diag
    r = np.einsum("ij,ij->i", matched - net_target, normals)
    plane = r[:, None] * normals
    centroid = ((rotation @ ctx.pivot_source + translation) - ctx.centre) / diag
    lever = net_target - centroid
    # torque (y - c) x r n and the Jacobian's rotation columns (x - c) x n, as one row-wise product
    both = _cross(np.concatenate([lever, matched - centroid]), np.concatenate([plane, normals]))
    m = len(r)
    jac = np.concatenate([both[m:], normals], axis=1)
    geometry = (dist / diag, r, plane, lever, both[:m], jac)
    ctx.residual_geometry = (pose.copy(), geometry)
    return geometry


def residual_inputs(ctx: EpisodeContext, pose: np.ndarray, level: int, level_scale, radius: float,
                    damping: float = 1e-3) -> np.ndarray:
    """Inputs (M + 1, 13) of the residual branch at ``pose``, normalised camera-frame units.

    Rows 0..M-1, per target point y with nearest dense source point x (normal n): lever arm y - c
    (c the moved source centroid), the point-to-plane residual vector r n (r = n.(x - y)) in coarse
    units (/ radius) and zoomed by the level's step s (tanh(r n / 2s)), the zoomed torque
    tanh((y - c) x r n / 0.6s) and tanh(r / 2s).
    Row M: the damped Gauss-Newton step of the point-to-plane residuals (rotation about c, radians;
    translation) zoomed, tanh(step / s) for translation and tanh(angle / s_rot) for rotation, then the
    same unzoomed (x 10), and a 1: what one linearised ICP step would do, in units of this level's moves.
    """
    dist, r, plane, lever, torque, jac = _residual_geometry(ctx, pose)
    zoom = 2.0 * float(level_scale[level])
    m = len(r)
    out = np.empty((m + 1, 13), dtype=np.float32)  # float64 arithmetic, cast once per element
    out[:m, 0:3] = lever
    out[:m, 3:6] = plane / radius
    # torch's vectorised float64 tanh: within an ulp of numpy's, the same float32 values (tested), 1/3 of its time
    zoomed = torch.from_numpy(np.concatenate([plane / zoom, torque / (0.3 * zoom), (r / zoom)[:, None]], axis=1))
    out[:m, 6:13] = zoomed.tanh_().numpy()
    step = gauss_newton_step(jac, r, 1.0 / (1.0 + (dist / (4 * zoom + 0.01)) ** 2), damping)
    rot_step = float(ctx.steps.rotation_rad[level])
    out[m] = np.concatenate([np.tanh(step[:3] / rot_step), np.tanh(step[3:] / (zoom / 2)), np.tanh(10 * step), [1.0]])
    return out


def gauss_newton_step(jac: np.ndarray, r: np.ndarray, weight: np.ndarray, damping: float) -> np.ndarray:
    """The damped, weighted Gauss-Newton step d (6,) of point-to-plane residuals ``r`` (M,) with
    Jacobian ``jac`` (M, 6) = [(x - c) x n, n]: (J^T W J / M + damping I) d = -J^T W r / M; d[:3] is a
    rotation about c (radians), d[3:] a translation (the residuals' units)."""
    weighted = (jac * weight[:, None]).T
    jtj = weighted @ jac / len(r) + damping * np.eye(6)
    return -np.linalg.solve(jtj, weighted @ r / len(r))


def polish_pose(ctx: EpisodeContext, pose: np.ndarray, iterations: int, sigma: float = 0.005,
                damping: float = 1e-6, tolerance: float = 1e-4) -> tuple[np.ndarray, int]:
    """Point-to-plane Gauss-Newton refinement of ``pose`` (target_T_source) on the residual
    branch's points: each iteration matches the residual target points, moved into the source
    frame, to their nearest dense source points p (normals n), and solves
    :func:`gauss_newton_step` for a motion of the source about its centroid c, with Cauchy weights
    1 / (1 + (d / sigma)^2) of the match distances d. Lengths are in units of the source diagonal
    (as the network's inputs). Stops after ``iterations`` or once a step is below ``tolerance``
    (radians and diagonals). Returns the pose and the iterations run."""
    pose = np.array(pose, dtype=float)
    diag = ctx.problem.diagonal
    target_cam = _residual_targets(ctx)[1]
    points, pivot = ctx.dense_tree.data, ctx.pivot_source
    for done in range(int(iterations)):
        rotation, translation = pose[:3, :3], pose[:3, 3]
        target_src = (target_cam - translation) @ rotation
        dist, nearest = ctx.dense_tree.query(target_src)
        normals = _rows(ctx.dense_normals, nearest)
        matched = np.take(points, nearest, axis=0)
        r = np.einsum("ij,ij->i", matched - target_src, normals) / diag
        jac = np.concatenate([_cross((matched - pivot) / diag, normals), normals], axis=1)
        step = gauss_newton_step(jac, r, 1.0 / (1.0 + (dist / (diag * sigma)) ** 2), damping)
        # p -> Rot(w) (p - c) + c + diag * tau in the source frame, then the pose
        turn = rotvec_to_matrix(step[:3])
        pose[:3, 3] = rotation @ (pivot - turn @ pivot + diag * step[3:]) + translation
        pose[:3, :3] = rotation @ turn
        if np.abs(step).max() < tolerance:
            return pose, done + 1
    return pose, int(iterations)


def _chamfer_gains(ctx: EpisodeContext, state: RegistrationState) -> np.ndarray:
    """(12,) drop of the target-to-source chamfer (the scorer's) of each candidate move."""
    candidates = candidate_poses(state.target_T_source, state.level, ctx.steps, ctx.pivot_source)
    return ctx.scorer(state.target_T_source) - ctx.scorer(candidates)


def _plane_distance(ctx: EpisodeContext, poses: np.ndarray) -> np.ndarray | float:
    """Mean |normal . displacement| of the visible source points between ``poses`` and the truth
    (what a partial view can show: sliding along a surface is left out)."""
    poses = np.asarray(poses, dtype=float)
    single = poses.ndim == 2
    poses = poses.reshape(-1, 4, 4)
    true = ctx.problem.target_T_source
    points, normals = ctx.plane_points[:, 0], ctx.plane_points[:, 1] @ true[:3, :3].T
    diff = poses - true[None]
    disp = np.einsum("kij,nj->kni", diff[:, :3, :3], points) + diff[:, None, :3, 3]
    out = np.abs(np.einsum("kni,ni->kn", disp, normals)).mean(axis=-1)
    return float(out[0]) if single else out


def _truth_distances(ctx: EpisodeContext, state: RegistrationState) -> tuple[np.ndarray, float]:
    """Distances to the true pose of the 12 candidate moves and of ``state`` itself: the mean point
    displacement of the source, or for the 'plane' expert the normal displacement of its visible points."""
    candidates = candidate_poses(state.target_T_source, state.level, ctx.steps, ctx.pivot_source)
    if ctx.plane_points is not None:
        return _plane_distance(ctx, candidates), _plane_distance(ctx, state.target_T_source)
    true, points = ctx.problem.target_T_source, ctx.net_source
    return pose_distance(candidates, true, points), pose_distance(state.target_T_source, true, points)


def _uses_chamfer(ctx: EpisodeContext, state: RegistrationState) -> bool:
    return ctx.chamfer_expert_from is not None and state.level >= ctx.chamfer_expert_from


def expert_labels(ctx: EpisodeContext, state: RegistrationState) -> tuple[int, int]:
    """(rotation label, translation label) of the expert at ``state`` (head indices, NONE = 6).

    The truth expert (default) labels the primitive whose candidate pose is nearest the true pose;
    from level ``ctx.chamfer_expert_from`` on, the chamfer expert labels the one that lowers the
    target-to-source chamfer most (what the greedy agent would do), none when no move lowers it."""
    if _uses_chamfer(ctx, state):
        gain = _chamfer_gains(ctx, state)
        rot, trans = int(np.argmax(gain[:6])), int(np.argmax(gain[6:]))
        return (rot if gain[rot] > 0 else NONE), (trans if gain[6 + trans] > 0 else NONE)
    dist, here = _truth_distances(ctx, state)
    rot = int(np.argmin(dist[:6]))
    trans = int(np.argmin(dist[6:]))
    return (rot if dist[rot] < here else NONE), (trans if dist[6 + trans] < here else NONE)


def expert_soft_labels(ctx: EpisodeContext, state: RegistrationState, temperature: float) -> tuple[np.ndarray, np.ndarray]:
    """Soft labels (7,) per head at ``state``: softmax over [gain of each primitive, 0 for none] /
    (temperature x the head's largest |gain|), gain = pose distance to the truth now minus after the
    move (what :func:`expert_labels` takes the argmax of), or the drop of the chamfer for the chamfer expert."""
    if _uses_chamfer(ctx, state):
        gain = _chamfer_gains(ctx, state)
    else:
        dist, here = _truth_distances(ctx, state)
        gain = here - dist
    out = []
    for head in (gain[:6], gain[6:12]):
        logits = np.append(head, 0.0) / (temperature * max(float(np.abs(head).max()), 1e-12))
        p = np.exp(logits - logits.max())
        out.append((p / p.sum()).astype(np.float32))
    return out[0], out[1]


def step_state(ctx: EpisodeContext, state: RegistrationState, rotation: int, translation: int) -> RegistrationState:
    """Apply one policy step (rotation primitive, then translation primitive; both none = stop)."""
    if rotation == NONE and translation == NONE:
        return apply_action(state, STOP, ctx.steps, ctx.pivot_source)
    if rotation != NONE:
        state = apply_action(state, int(rotation), ctx.steps, ctx.pivot_source)
    if translation != NONE:
        state = apply_action(state, 6 + int(translation), ctx.steps, ctx.pivot_source)
    return state


@dataclass
class StepRecord:
    """One visited state of one episode (what imitation and PPO train on)."""

    episode: int
    pose: np.ndarray
    level: int
    action: tuple[int, int]
    label: tuple[int, int] | None = None
    log_prob: float = 0.0
    value: float = 0.0
    reward: float = 0.0
    done: bool = False
    soft: tuple[np.ndarray, np.ndarray] | None = None
    """soft labels (7,) per head (``soft_temperature`` > 0 in :func:`run_episodes`)."""
    forced: bool = False
    """the stop was the level budget's, not the policy's (its ``log_prob`` is of the overridden action)."""


@dataclass
class EpisodeResult:
    final: list[RegistrationState]
    steps_taken: list[int]
    records: list[StepRecord] = field(default_factory=list)
    trajectories: list[list[np.ndarray]] | None = None


def moved_sources(contexts: list[EpisodeContext], poses: list[np.ndarray]) -> torch.Tensor:
    """The network's source clouds (B, N, 3), float32: each context's source points moved by its
    target_T_source pose, centred and scaled as its target is."""
    return torch.from_numpy(np.stack([
        ((c.net_source @ p[:3, :3].T + p[:3, 3] - c.centre) / c.problem.diagonal).astype(np.float32)
        for c, p in zip(contexts, poses)]))


def attach_encoder_indices(policy, contexts: list[EpisodeContext], poses: list[np.ndarray],
                           source: torch.Tensor | None = None, target: torch.Tensor | None = None) -> tuple[list, list]:
    """The encoder's sampling and grouping indices (FPS, ball query) of the episodes' sources at
    ``poses`` and of their targets, one batch for all; kept in each context (``source_idx``,
    ``target_idx``) so training batches of its states skip FPS and ball query. Returns the batched
    (source_idx, target_idx). ``source`` / ``target``: the network's clouds (:func:`moved_sources`
    at ``poses``, the stacked ``net_target``), when the caller has them already."""
    target = torch.from_numpy(np.stack([c.net_target for c in contexts])) if target is None else target
    source = moved_sources(contexts, poses) if source is None else source
    n = len(contexts)
    if target.shape == source.shape:  # one batch for both: FPS and ball query treat every cloud on its own
        both = policy.encoder.indices(torch.cat([target, source]))
        target_idx, source_idx = [(a[:n], b[:n]) for a, b in both], [(a[n:], b[n:]) for a, b in both]
    else:
        target_idx, source_idx = policy.encoder.indices(target), policy.encoder.indices(source)
    for i, c in enumerate(contexts):
        c.initial_pose = np.array(poses[i], dtype=float)
        c.source_idx = [(a[i:i + 1], b[i:i + 1]) for a, b in source_idx]
        c.target_idx = [(a[i:i + 1], b[i:i + 1]) for a, b in target_idx]
    return source_idx, target_idx


def _act(policy, contexts, states, net, n, source_idx, target_features, mode, step_fn, encoded_cache,
         source_features=None):
    """One batched network call for the episodes ``net``: (rotation, translation, value, log-prob) per
    episode. With ``step_fn``, a call at the same episodes and poses as its last (a stop moved only
    the level) reuses the source embedding held in ``encoded_cache[0]``. ``source_features`` (n, D):
    the episodes' source embeddings to use instead of embedding the source at its current pose."""
    everyone = len(net) == n
    sel = slice(None) if everyone else torch.as_tensor(net)
    poses = [states[i].target_T_source for i in net]
    idx = source_idx if everyone else [(a[sel], b[sel]) for a, b in source_idx]
    if source_features is not None:  # embedded once, at the initial poses
        feats = source_features[sel]
    elif step_fn is not None:  # a stop leaves every pose as it was: only the level (and the residual zoom) changes
        encoded = encoded_cache[0]
        if not (encoded is not None and encoded[0] == net and all(np.array_equal(a, b) for a, b in zip(encoded[1], poses))):
            source = moved_sources([contexts[i] for i in net], poses)
            encoded = encoded_cache[0] = (net, [pose.copy() for pose in poses], step_fn.encode(source, idx if idx else None))
        feats = encoded[2]
    else:
        feats = policy.encode(moved_sources([contexts[i] for i in net], poses), idx if idx else None)[0]
    levels = torch.as_tensor([states[i].level for i in net])
    residual = None
    if policy.config.residual:
        residual = torch.from_numpy(np.stack([
            residual_inputs(contexts[i], pose, states[i].level, policy.config.level_scale, policy.coarse_radius)
            for i, pose in zip(net, poses)]))
    if step_fn is not None:
        rotation_logits, translation_logits = step_fn.heads(feats, target_features[sel], levels, residual)
        out = PolicyOutput(rotation_logits, translation_logits, torch.zeros(len(net)))
    else:
        out = policy.heads_from_features(feats, target_features[sel], levels, residual)
    if mode == "sample":
        dist_r = torch.distributions.Categorical(logits=out.rotation_logits)
        dist_t = torch.distributions.Categorical(logits=out.translation_logits)
        act_r, act_t = dist_r.sample(), dist_t.sample()
        logp = (dist_r.log_prob(act_r) + dist_t.log_prob(act_t)).numpy()
    else:
        act_r, act_t = out.rotation_logits.argmax(-1), out.translation_logits.argmax(-1)
        logp = np.zeros(len(net))
    return act_r.numpy(), act_t.numpy(), out.value.numpy(), logp


@torch.inference_mode()
def run_episodes(policy: ReaperPolicy, contexts: list[EpisodeContext], inits: list[np.ndarray], max_steps: int,
                 mode: str = "greedy", beta: float = 0.0, rng: np.random.Generator | None = None,
                 record: bool = False, label: bool = False, eta: float = 0.5,
                 keep_trajectories: bool = False, level_budget: int = 0,
                 soft_temperature: float = 0.0, step_fn=None, source_embedding: str = "current") -> EpisodeResult:
    """Run one episode per context in lock-step batches.

    ``level_budget`` > 0: after that many moves at one level the agent takes stop (refine) itself,
    so an episode ends within 8 x level_budget steps even where the network keeps moving.

    mode ``greedy``: argmax of each head; ``sample``: sample both heads (PPO rollouts).
    With ``beta`` > 0 the expert acts instead of the policy with that probability (DAgger mixing).
    ``label`` adds the expert's labels to the records (and soft labels when ``soft_temperature`` > 0);
    rewards (Eq. 2, ``eta``) need scorers.
    ``step_fn`` (greedy mode without records only): a :class:`policies.inference.GreedyStep` of
    ``policy`` that computes the heads' logits of a step instead of the eager modules.
    ``source_embedding``: "current" (the paper's state, and what the policies are trained on) embeds
    the source at its current pose every step; "initial" embeds it once, at its initial pose, like the
    target, and leaves what changes from step to step to the residual branch: one encoder call per
    episode instead of one per step (docs/reaper.md, "Source embedded once").
    """
    if step_fn is not None and (mode != "greedy" or record):
        raise ValueError("run_episodes: step_fn is for greedy episodes without records (it has no value head)")
    if source_embedding not in SOURCE_EMBEDDINGS:
        raise ValueError(f"run_episodes: source_embedding: expected one of {SOURCE_EMBEDDINGS}, got {source_embedding!r}")
    rng = rng or np.random.default_rng(0)
    n = len(contexts)
    states = [RegistrationState(np.asarray(p, dtype=float).copy()) for p in inits]
    taken = [0] * n
    at_level = [0] * n
    records: list[StepRecord] = []
    trajectories = [[s.target_T_source] for s in states] if keep_trajectories else None
    target = torch.from_numpy(np.stack([c.net_target for c in contexts]))
    initial = moved_sources(contexts, [s.target_T_source for s in states])
    # FPS / ball query only: the source features come each step
    source_idx, target_idx = attach_encoder_indices(policy, contexts, [s.target_T_source for s in states],
                                                    initial, target)

    def encode(clouds, idx):  # the same features through the (traced) step's encoder
        return step_fn.encode(clouds, idx or None) if step_fn is not None else policy.encode(clouds, idx or None)[0]

    source_features = None
    if source_embedding == "initial":
        if initial.shape == target.shape:  # one call for both: the encoder embeds every cloud of a batch on its own
            both = encode(torch.cat([target, initial]), [(torch.cat([a, c]), torch.cat([b, d]))
                                                         for (a, b), (c, d) in zip(target_idx, source_idx)])
            target_features, source_features = both[:n], both[n:]
        else:
            target_features, source_features = encode(target, target_idx), encode(initial, source_idx)
    else:
        target_features = encode(target, target_idx)
    chamfer = [c.scorer(s.target_T_source) if c.scorer is not None else 0.0 for c, s in zip(contexts, states)]
    encoded_cache: list = [None]  # (episodes, their poses, source features) of step_fn's last encoding
    # greedy inference skips the network where the level budget forces the stop anyway
    skip_forced = step_fn is not None and bool(level_budget) and beta == 0 and not label
    for _ in range(max_steps):
        active = [i for i in range(n) if not states[i].done]
        if not active:
            break
        net = [i for i in active if not (skip_forced and at_level[i] >= level_budget)]
        position = {i: j for j, i in enumerate(net)}
        act_r = act_t = values = logp = np.zeros(0)
        if net:
            act_r, act_t, values, logp = _act(policy, contexts, states, net, n, source_idx, target_features, mode,
                                              step_fn, encoded_cache, source_features)
        for i in active:
            j = position.get(i)
            ctx, state = contexts[i], states[i]
            labels = expert_labels(ctx, state) if (label or beta > 0) else None
            action = (int(act_r[j]), int(act_t[j])) if j is not None else (NONE, NONE)
            if beta > 0 and rng.random() < beta:
                action = labels
            forced = bool(level_budget and at_level[i] >= level_budget)
            if forced:
                action = (NONE, NONE)
            new_state = step_state(ctx, state, *action)
            at_level[i] = 0 if new_state.level != state.level else at_level[i] + 1
            reward = 0.0
            if ctx.scorer is not None:
                if action == (NONE, NONE):
                    reward = -eta
                else:
                    cd = ctx.scorer(new_state.target_T_source)
                    reward = eta if cd < chamfer[i] else -eta  # Eq. 2 as artpose.mdp.step_reward: a tie does not lower
                    chamfer[i] = cd
            taken[i] += 1
            if record:
                soft = expert_soft_labels(ctx, state, soft_temperature) if (label and soft_temperature > 0) else None
                records.append(StepRecord(i, state.target_T_source, state.level, action, labels, float(logp[j]),
                                          float(values[j]), reward, new_state.done, soft, forced))
            states[i] = new_state
            if trajectories is not None and action != (NONE, NONE):
                trajectories[i].append(new_state.target_T_source)
    return EpisodeResult(states, taken, records, trajectories)


def problems_from_split(split_dir, split: str = "train", categories=None, exclude_categories=(),
                        num_source: int = 1024, min_target: int = 32, limit: int = 0) -> list[Problem]:
    """Root-part problems of a benchmark split (artpose.data): source sampled on the root part's
    mesh (seeded by the case's position), target = the observed points labelled with root links."""
    from artpose.data import load_split

    problems = []
    for index, case in enumerate(load_split(split_dir, split=split, categories=categories)):
        if case.category in exclude_categories:
            continue
        model = case.load_model()
        observation = case.load_observation()
        truth = case.load_ground_truth()
        root = model.root_part
        source, normals = root.mesh.sample_with_normals(num_source, np.random.default_rng(index))
        labels = [observation.link_names.index(n) for n in root.links if n in observation.link_names]
        target = observation.points[np.isin(observation.labels, labels)]
        if len(source) == 0 or len(target) < min_target:
            continue
        problems.append(Problem(source, target, np.asarray(truth.camera_T_link[root.frame_link], dtype=float),
                                object_diagonal=model.diagonal, name=case.id, category=case.category,
                                source_normals=normals))
        if limit and len(problems) >= limit:
            break
    return problems


def perturbed_inits(problems: list[Problem], rng: np.random.Generator, max_angle_deg: float,
                    max_translation_frac: float) -> list[np.ndarray]:
    """Initial poses like the refine protocol's: the truth turned by <= max_angle and shifted by
    <= max_translation_frac x object diagonal."""
    from artpose.geometry import perturb_pose

    return [perturb_pose(p.target_T_source, rng, np.radians(max_angle_deg), max_translation_frac * p.object_diagonal)
            for p in problems]


def pose_errors(problems: list[Problem], poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Rotation errors (degrees) and translation errors (fraction of the object diagonal)."""
    from artpose.geometry import rotation_error_deg

    rot = np.array([float(rotation_error_deg(p.target_T_source, q)) for p, q in zip(problems, poses)])
    trans = np.array([np.linalg.norm(p.target_T_source[:3, 3] - q[:3, 3]) / p.object_diagonal
                      for p, q in zip(problems, poses)])
    return rot, trans
