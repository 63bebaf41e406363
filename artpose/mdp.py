"""Registration as a Markov decision process (paper section 3.2): a gymnasium environment, the
reward of Eq. 2 and an expert that labels the best action (Eq. 1's imitation targets); and the
same MDP as a vector environment (:class:`artpose.vector_mdp.RegistrationVectorEnv`, re-exported
here), a batch of episodes whose step is the learned policy's, a rotation and / or a translation:
the policy's training and inference run in it.

The fast non-gym core (actions, magnitudes, state, transitions, batched chamfer, the reward's
bookkeeping :class:`ChamferReward`) lives in :mod:`artpose.actions` and the :class:`Expert` in
:mod:`artpose.expert`, where both environments and the greedy agent take them from; they are
re-exported here, so
``from artpose.mdp import candidate_poses, ChamferScorer, step_reward`` works.

- State: the source cloud moved by the current estimate ``target_T_source``, the target cloud,
  the magnitude ``level`` and the ``step`` counter (observation: :func:`encode_observation`).
- Actions: 0-5 rotate about camera +-x, +-y, +-z (about the moved source's centroid), 6-11
  translate along them, 12 stop = refine (next finer level; ends the episode at the finest).
- Reward (Eq. 2): ``+eta`` when a move lowers the chamfer distance, ``-eta`` when it does not
  (equal counts as not lowering) and on stop; ``eta = 0.5``.
- Termination: stop at the finest level. Truncation: ``max_steps`` actions.
- Expert: :class:`Expert` (its rules, labels and soft labels live in :mod:`artpose.expert`).

``gymnasium.make("artpose/Registration-v0", ...)`` works after ``import artpose``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from artpose.actions import (  # noqa: F401  (re-exported core)
    ACTION_NAMES, CHAMFER_MODES, NO_MOVE, NUM_ACTIONS, NUM_MOVES, ROTATION_ACTIONS, STOP, TRANSLATION_ACTIONS,
    ChamferReward, ChamferScorer, MagnitudeSchedule, RegistrationState, StepSizes, action_delta,
    apply_action, candidate_poses, check_action, encode_observation, paired_actions, pose_distance, step_reward,
    subsample, transition,
)
from artpose.expert import Expert, best_action, expert_action, expert_costs, head_labels  # noqa: F401
from artpose.errors import ConfigError, DataError
from artpose.geometry import (
    bounding_box_diagonal, check_rigid, make_pose, perturb_pose, rotation_error_deg, transform_points,
)

__all__ = [
    "ACTION_NAMES", "NUM_ACTIONS", "NUM_MOVES", "STOP", "ROTATION_ACTIONS", "TRANSLATION_ACTIONS",
    "MagnitudeSchedule", "StepSizes", "RegistrationState", "action_delta", "candidate_poses", "apply_action",
    "ChamferScorer", "ChamferReward", "pose_distance", "encode_observation", "subsample", "head_labels",
    "step_reward", "expert_costs", "expert_action", "Expert", "EpisodeSource", "RegistrationEnv", "demo_pair",
    "ENV_ID", "EpisodeSpec", "BatchSettings", "RegistrationVectorEnv",
]

log = logging.getLogger(__name__)

ENV_ID = "artpose/Registration-v0"
# observed coordinates are in object diagonals from the target centroid; translations of <= 3.2 % per
# step cannot leave this box within any sensible step budget, points beyond it are clipped
OBS_BOUND = 16.0


# ---------------------------------------------------------------- episode sources
@dataclass
class EpisodeSource:
    """One registration problem: ``source`` model points (source frame), ``target`` observed points
    (camera frame), the true camera_T_source, the object ``diagonal`` (metres) and an ``id``."""

    source: np.ndarray
    target: np.ndarray
    true_target_T_source: np.ndarray
    diagonal: float
    id: str = "pair"


def _box_mesh(size: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return corners * size + centre, faces


def demo_pair(seed: int = 0, num_source: int = 2048, num_target: int = 1024, noise_frac: float = 0.002,
              ) -> EpisodeSource:
    """A small synthetic problem with no files: an asymmetric cabinet-like block (a body, a top box
    and a handle; 0.78 m diagonal) seen from one side (faces turned away from the camera culled,
    sensor noise ``noise_frac`` of the diagonal), at a seeded true pose 1.5 m in front of the camera."""
    from artpose.model import Mesh

    rng = np.random.default_rng(seed)
    meshes = [Mesh(*_box_mesh(np.array(s), np.array(c))) for s, c in (
        ((0.50, 0.36, 0.30), (0.0, 0.0, 0.0)),
        ((0.24, 0.36, 0.14), (0.13, 0.0, 0.22)),
        ((0.04, 0.20, 0.04), (-0.27, 0.05, -0.05)),
    )]
    mesh = Mesh.concatenate(meshes)
    source = mesh.sample(num_source, rng)
    camera_T_source = make_pose(perturb_pose(np.eye(4), rng, np.pi, 0.0)[:3, :3], np.array([0.0, 0.0, 1.5]))
    # visible points: surface sampled densely, kept where the face normal looks at the camera
    tri = mesh.vertices[mesh.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    areas = mesh.triangle_areas
    face = rng.choice(len(areas), size=4 * num_target, p=areas / areas.sum())
    u, v = rng.random(len(face)), rng.random(len(face))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    pts = tri[face, 0] + u[:, None] * (tri[face, 1] - tri[face, 0]) + v[:, None] * (tri[face, 2] - tri[face, 0])
    pts_cam = transform_points(camera_T_source, pts)
    n_cam = normals[face] @ camera_T_source[:3, :3].T
    visible = np.einsum("ij,ij->i", n_cam, pts_cam) < 0
    target = pts_cam[visible][:num_target]
    diagonal = bounding_box_diagonal(mesh.vertices)
    target = target + rng.normal(scale=noise_frac * diagonal, size=target.shape)
    return EpisodeSource(source, target, camera_T_source, diagonal, f"demo-{seed}")


class _SplitEpisodes:
    """Root-part registration problems drawn from a benchmark split (artpose.data)."""

    def __init__(self, split_dir: str | Path, split: str, num_source: int, min_target: int):
        from artpose.data import load_split

        self.cases = load_split(split_dir, split=split)
        if not self.cases:
            raise DataError(f"{split_dir}: expected cases in split {split!r}, found none")
        self.num_source = num_source
        self.min_target = min_target
        self._cache: dict[int, EpisodeSource | None] = {}

    def _load(self, index: int) -> EpisodeSource | None:
        if index not in self._cache:
            case = self.cases[index]
            model = case.load_model()
            observation = case.load_observation()
            truth = case.load_ground_truth()
            root = model.root_part
            source = root.mesh.sample(self.num_source, np.random.default_rng(index))
            labels = [observation.link_names.index(n) for n in root.links if n in observation.link_names]
            target = observation.points[np.isin(observation.labels, labels)]
            if len(source) == 0 or len(target) < self.min_target:
                log.info("case %s: %d observed root points, skipped", case.id, len(target))
                self._cache[index] = None
            else:
                self._cache[index] = EpisodeSource(source, target, np.asarray(truth.camera_T_link[root.frame_link]),
                                                   model.diagonal, case.id)
        return self._cache[index]

    def sample(self, rng: np.random.Generator) -> EpisodeSource:
        for _ in range(100):
            episode = self._load(int(rng.integers(len(self.cases))))
            if episode is not None:
                return episode
        raise DataError(f"split: expected cases with at least {self.min_target} observed root points, found none in 100 draws")


# ---------------------------------------------------------------- the environment
class RegistrationEnv(gym.Env):
    """Root-part registration as a gymnasium environment (see the module docstring).

    Episodes come from a given ``source``/``target``/``true_target_T_source`` triple, or from the
    root parts of a benchmark split (``split_dir``, ``split``), or, with neither, from
    :func:`demo_pair`. Each reset perturbs the true pose by a rotation <= ``max_init_rotation_deg``
    and a translation <= ``max_init_translation_frac`` of the diagonal (``options["init_target_T_source"]``
    sets the start instead) and draws ``num_points`` source and target points (with replacement when
    a cloud is smaller). Randomness comes only from ``reset(seed=...)``.

    Observation (Dict): ``source`` and ``target`` float32 (num_points, 3), camera frame minus the target
    centroid, divided by the diagonal; ``level`` Discrete(levels); ``step`` Discrete(max_steps + 1).
    ``info``: chamfer_m, pose_distance_m, rotation_error_deg, translation_error_m, level, target_T_source, episode_id
    (not ``episode``: gymnasium's RecordEpisodeStatistics writes its statistics there), clipped_points (points
    of the source and target clouds beyond ``OBS_BOUND`` diagonals of the target centroid, clipped onto the
    box: a stray observed point, or source points an estimate moved far off; a warning the first time).
    No rendering.
    """

    metadata = {"render_modes": []}

    def __init__(self, source: np.ndarray | None = None, target: np.ndarray | None = None,
                 true_target_T_source: np.ndarray | None = None, split_dir: str | Path | None = None,
                 split: str = "train", num_points: int = 512, max_init_rotation_deg: float = 30.0,
                 max_init_translation_frac: float = 0.05, eta: float = 0.5, max_steps: int = 200,
                 chamfer_mode: str = "target-to-source", schedule: MagnitudeSchedule | None = None,
                 diagonal: float | None = None, scorer_points: int = 2048, render_mode: str | None = None):
        super().__init__()
        if chamfer_mode not in CHAMFER_MODES:
            raise ConfigError(f"chamfer_mode: expected one of {CHAMFER_MODES}, got {chamfer_mode!r}")
        if num_points < 1 or max_steps < 1:
            raise ConfigError(f"num_points and max_steps: expected positive integers, got {num_points}, {max_steps}")
        if not np.isfinite(eta) or eta < 0:
            raise ConfigError(f"eta: expected a finite reward magnitude >= 0, got {eta}")
        if scorer_points < 1:
            raise ConfigError(f"scorer_points: expected a positive integer, got {scorer_points}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode: expected None (this environment does not render), got {render_mode!r}")
        self.schedule = schedule or MagnitudeSchedule()
        self.num_points, self.max_steps, self.eta = int(num_points), int(max_steps), float(eta)
        self.max_init_rotation = np.radians(max_init_rotation_deg)
        self.max_init_translation_frac = float(max_init_translation_frac)
        self.chamfer_mode = chamfer_mode
        self.scorer_points = int(scorer_points)
        self.render_mode = render_mode
        self._fixed: EpisodeSource | None = None
        self._split: _SplitEpisodes | None = None
        if source is not None or target is not None:
            if source is None or target is None or true_target_T_source is None:
                raise ConfigError("RegistrationEnv: expected source, target and true_target_T_source together")
            self._fixed = self._check_pair(source, target, true_target_T_source, diagonal)
        elif split_dir is not None:
            self._split = _SplitEpisodes(split_dir, split, self.scorer_points, min_target=16)
        else:
            self._fixed = demo_pair(0)
        n = self.num_points
        self.observation_space = spaces.Dict({
            "source": spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(n, 3), dtype=np.float32),
            "target": spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(n, 3), dtype=np.float32),
            "level": spaces.Discrete(self.schedule.num_levels),
            "step": spaces.Discrete(self.max_steps + 1),
        })
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self.episode: EpisodeSource | None = None
        self.state: RegistrationState | None = None
        self._clipped, self._warned_clipping = 0, False

    @staticmethod
    def _check_pair(source, target, true_pose, diagonal) -> EpisodeSource:
        from artpose.registration import check_clouds

        src, tgt, pose = check_clouds(source, target, min_points=3, init=true_pose)
        diag = bounding_box_diagonal(src) if diagonal is None else float(diagonal)
        return EpisodeSource(src, tgt, pose, diag)

    # ------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        self.episode = self._fixed if self._split is None else self._split.sample(rng)
        ep = self.episode
        self.steps = self.schedule.scaled(ep.diagonal)
        self.source_points = subsample(ep.source, self.scorer_points, rng)
        self.target_points = ep.target
        self.pivot_source = self.source_points.mean(axis=0)
        self.obs_source = subsample(self.source_points, self.num_points, rng, replace_if_short=True)
        self.obs_target = subsample(self.target_points, self.num_points, rng, replace_if_short=True)
        scorer = ChamferScorer(self.source_points, subsample(self.target_points, self.scorer_points, rng),
                               self.chamfer_mode)
        self.expert = Expert(ep.true_target_T_source, self.source_points, self.steps, self.pivot_source)
        options = options or {}
        if options.get("init_target_T_source") is not None:
            start = check_rigid(options["init_target_T_source"], "init_target_T_source")
        else:
            start = perturb_pose(ep.true_target_T_source, rng, self.max_init_rotation,
                                 self.max_init_translation_frac * ep.diagonal)
            # perturb_pose turns about the source origin; keep the documented convention of turning
            # about the source centroid so the translation error stays within its bound
            centre_true = transform_points(ep.true_target_T_source, self.pivot_source[None])[0]
            centre_start = transform_points(start, self.pivot_source[None])[0]
            shift = (start[:3, 3] - ep.true_target_T_source[:3, 3])
            start[:3, 3] += centre_true + shift - centre_start
        self.state = RegistrationState(start, 0, 0)
        self._reward = ChamferReward(scorer, start, self.eta)
        return self._observation(), self._info()

    def step(self, action):
        if self.state is None:
            raise ConfigError("step: expected reset() before step()")
        action = check_action(action)
        self.state, reward = transition(self.state, [action], self.steps, self.pivot_source, self._reward)
        terminated = self.state.done
        truncated = not terminated and self.state.step >= self.max_steps
        return self._observation(), reward, terminated, truncated, self._info()

    @property
    def scorer(self) -> ChamferScorer:
        """The episode's chamfer scorer (``chamfer_mode``, ``scorer_points`` per cloud)."""
        return self._reward.scorer

    @property
    def chamfer(self) -> float:
        """Chamfer distance (metres) of the current estimate, the one Eq. 2 compares."""
        return self._reward.chamfer

    @chamfer.setter
    def chamfer(self, value: float) -> None:
        self._reward.chamfer = value

    # ------------------------------------------------------------ helpers
    def _observation(self) -> dict[str, Any]:
        obs = encode_observation(self.obs_source, self.obs_target, self.state, self.steps.diagonal)
        self._clipped = 0
        for cloud in ("source", "target"):  # a stray point far off stays inside the observation space
            outside = np.abs(obs[cloud]).max(axis=1) > OBS_BOUND
            if outside.any():
                self._clipped += int(outside.sum())
                obs[cloud] = np.clip(obs[cloud], -OBS_BOUND, OBS_BOUND)
        if self._clipped and not self._warned_clipping:
            self._warned_clipping = True
            log.warning("RegistrationEnv: %d points of the source and target clouds lie more than %g diagonals from "
                        "the target centroid and were clipped to the observation box (info['clipped_points'] counts "
                        "them per step)", self._clipped, OBS_BOUND)
        obs["step"] = min(obs["step"], self.max_steps)
        obs["level"] = np.int64(obs["level"])
        obs["step"] = np.int64(obs["step"])
        return obs

    def _info(self) -> dict[str, Any]:
        pose, truth = self.state.target_T_source, self.episode.true_target_T_source
        centre_err = (transform_points(pose, self.pivot_source[None]) - transform_points(truth, self.pivot_source[None]))[0]
        return {
            "chamfer_m": float(self.chamfer),
            "pose_distance_m": pose_distance(pose, truth, self.expert.points),
            "rotation_error_deg": float(rotation_error_deg(pose, truth)),
            "translation_error_m": float(np.linalg.norm(centre_err)),
            "level": int(self.state.level),
            "target_T_source": pose.copy(),
            "episode_id": self.episode.id,
            "clipped_points": self._clipped,
        }

    def render(self) -> None:
        """Nothing to render (``metadata["render_modes"]`` is empty): plot ``info["target_T_source"]``
        yourself, as examples/mdp_episode.py does."""
        return None

    def expert_action(self) -> int:
        """The expert's label for the current state."""
        return self.expert.action(self.state)

    def episode_spec(self) -> "EpisodeSpec":
        """This episode from its current pose, as an episode of :class:`RegistrationVectorEnv`: its
        step sizes, pivot, scorer and expert."""
        if self.state is None:
            raise ConfigError("episode_spec: expected reset() first")
        return EpisodeSpec(self.state.target_T_source.copy(), self.steps, self.pivot_source, self.scorer, self.expert)

    def candidate_chamfers(self) -> np.ndarray:
        """Chamfer distances (12,) of the 12 moves from the current state, one batched query."""
        return self.scorer(candidate_poses(self.state.target_T_source, self.state.level, self.steps, self.pivot_source))


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="artpose.mdp:RegistrationEnv")

from artpose.vector_mdp import BatchSettings, EpisodeSpec, RegistrationVectorEnv  # noqa: E402,F401  (re-exported)
