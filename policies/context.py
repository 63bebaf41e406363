"""An episode's fixed inputs (:class:`EpisodeContext`): the network's point subsets, the step sizes,
the rotation pivot, the residual branch's dense source and what the expert and the reward need;
and the network's source clouds and encoder indices of a batch of contexts."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from scipy.spatial import cKDTree

from artpose.actions import ChamferScorer, MagnitudeSchedule, StepSizes, subsample, subsample_rows
from policies.problems import Problem

__all__ = ["EpisodeContext", "ContextOptions", "make_context", "training_context", "LazyNormals", "estimate_normals",
           "dense_copy", "moved_sources", "attach_encoder_indices"]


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
    (:attr:`ContextOptions.residual_points`); None = net_target."""
    chamfer_expert_from: int | None = None
    """levels from which the expert labels by chamfer instead of by the true pose (None: never)."""
    plane_points: np.ndarray | None = None
    """source-frame points (near the observation at the true pose) and their normals, (M, 2, 3):
    the 'plane' truth expert measures only their displacement along the normals."""
    residual_target_cam: tuple[np.ndarray, np.ndarray] | None = None
    """the residual branch's target points, normalised (float64) and in the camera frame (metres),
    cached by :func:`policies.residual.residual_inputs`."""
    residual_geometry: tuple | None = None
    """(pose, its nearest-neighbour geometry) of the last :func:`policies.residual.residual_inputs` call, for reuse at the same pose."""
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
    boxes (``compact_nodes=False``): the same nearest neighbours as a median-split tree, built faster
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


@dataclass(frozen=True)
class ContextOptions:
    """How :func:`make_context` builds an episode's inputs beyond the encoder's points."""

    schedule: MagnitudeSchedule = MagnitudeSchedule()
    """the magnitude levels the episode runs (scaled by the problem's diagonal)."""
    with_scorer: bool = False
    """add the chamfer scorer of the reward (Eq. 2)."""
    scorer_points: int = 512
    """points of each cloud in the scorer."""
    dense_points: int = 1024
    """source points of the residual branch's dense copy (when none is passed in)."""
    residual_points: int = 0
    """> num_points: the residual branch uses that many target points (repeated when the target has
    fewer) instead of the encoder's; drawn last, so other draws do not change."""
    chamfer_expert_from: int | None = None
    """the expert labels by chamfer from this level on (adds the scorer); None: never."""
    plane_expert: bool = False
    """add the 'plane' truth expert's points (needs the problem's true pose)."""
    mesh_normals: bool = False
    """a dense copy made here takes the problem's ``source_normals`` (when it has them) instead of PCA normals."""


def make_context(problem: Problem, num_points: int, rng: np.random.Generator,
                 options: ContextOptions = ContextOptions(), dense: tuple[cKDTree, np.ndarray] | None = None,
                 ) -> EpisodeContext:
    """The inputs of one episode on ``problem``: ``num_points`` source and target points for the
    encoder (drawn by ``rng``, with repetition when a cloud has fewer) and what ``options`` adds.
    ``dense`` (tree, normals) of the problem's source may be passed in to reuse it; otherwise it is
    made here (:func:`dense_copy`)."""
    source = subsample(problem.source, num_points, rng, replace_if_short=True)
    target = subsample(problem.target, num_points, rng, replace_if_short=True)
    centre = problem.target.mean(axis=0)
    net_target = ((target - centre) / problem.diagonal).astype(np.float32)
    if dense is None:
        dense = dense_copy(problem.source, options.dense_points, rng,
                           problem.source_normals if options.mesh_normals else None)
    scorer = None
    if options.with_scorer or options.chamfer_expert_from is not None:
        scorer = ChamferScorer(subsample(problem.source, options.scorer_points, rng),
                               subsample(problem.target, options.scorer_points, rng))
    residual_target = None
    if options.residual_points > num_points:
        residual_target = subsample(problem.target, options.residual_points, rng, replace_if_short=True)
        residual_target = ((residual_target - centre) / problem.diagonal).astype(np.float32)
    plane_points = None
    if options.plane_expert and problem.target_T_source is not None:
        plane_points = _plane_points(problem, source, dense)
    return EpisodeContext(problem, options.schedule.scaled(problem.diagonal), problem.source.mean(axis=0), source,
                          net_target, centre, dense[0], dense[1], scorer, residual_target=residual_target,
                          chamfer_expert_from=options.chamfer_expert_from, plane_points=plane_points)


def _plane_points(problem: Problem, source: np.ndarray, dense: tuple) -> np.ndarray:
    """(M, 2, 3) the 'plane' expert's source points (those within 2 % of the diagonal of the
    observation at the true pose; all when fewer than 8) and the normals of their nearest dense points."""
    true = problem.target_T_source
    near, _ = cKDTree(problem.target).query(source @ true[:3, :3].T + true[:3, 3])
    visible = near < 0.02 * problem.diagonal
    if visible.sum() < 8:
        visible[:] = True
    _, nearest = dense[0].query(source[visible])
    return np.stack([source[visible], dense[1][nearest]], axis=1)


def training_context(problem: Problem, config, rng: np.random.Generator, experts: bool = True,
                     with_scorer: bool = False) -> EpisodeContext:
    """:func:`make_context` with a training config's (:class:`policies.config.ReaperConfig`)
    options: its points, residual-branch sizes and normals, and with ``experts`` what its expert
    needs (the chamfer scorer from ``chamfer_expert_from``, the plane expert's points);
    ``with_scorer``: the scorer of PPO's rewards."""
    options = ContextOptions(with_scorer=with_scorer, dense_points=config.dense_points,
                             residual_points=config.residual_points, mesh_normals=config.normals == "mesh")
    if experts:
        options = replace(options, chamfer_expert_from=config.chamfer_expert_from, plane_expert=config.expert == "plane")
    return make_context(problem, config.num_points, rng, options)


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
