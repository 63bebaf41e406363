"""The registration MDP's non-gym core: actions, step magnitudes, state, transitions, batched
chamfer scoring and the reward of Eq. 2 (the expert is :mod:`artpose.expert`).

This is the fast part that the greedy agent (:mod:`baselines.greedy`) and the gymnasium
environments (:mod:`artpose.mdp`: the one-action environment, and the vector environment in which
the learned policy trains and runs) share: a step is :func:`transition` (:func:`apply_actions`,
then :class:`ChamferReward`), and :class:`artpose.expert.Expert` labels states.

Actions (13): 0-5 rotate about camera +x, -x, +y, -y, +z, -z; 6-11 translate along camera +x, -x,
+y, -y, +z, -z; 12 ``stop``. A move changes the estimate ``target_T_source`` by a delta applied
on the left, in camera axes:

- a rotation turns the moved source about its own centroid, ``c = target_T_source @ pivot_source``
  (``pivot_source`` = source centroid in the source frame), so rotating does not shift the cloud;
- a translation shifts it along a camera axis.

Magnitudes go coarse to fine (:class:`MagnitudeSchedule`, rotations in degrees, translations as a
fraction of the object's diagonal, scaled to metres by :meth:`MagnitudeSchedule.scaled`). The
current magnitude index ``level`` is part of the state. ``stop`` means *refine*: it moves to the
next finer level, and ends the episode when taken at the finest one. The state
``(target_T_source, level, step)`` is therefore Markov.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from artpose.errors import ConfigError, RegistrationError
from artpose.geometry import NearestNeighbours, axis_angle_matrix, batched_chamfer, check_rigid

__all__ = [
    "ACTION_NAMES", "NUM_ACTIONS", "NUM_MOVES", "STOP", "ROTATION_ACTIONS", "TRANSLATION_ACTIONS",
    "CHAMFER_MODES", "MagnitudeSchedule", "StepSizes", "RegistrationState", "action_delta",
    "candidate_poses", "apply_action", "apply_actions", "check_action", "ChamferScorer", "pose_distance", "subsample",
    "subsample_rows", "encode_observation", "step_reward", "ChamferReward", "NO_MOVE", "paired_actions", "transition",
]

ACTION_NAMES: tuple[str, ...] = (
    "rot+x", "rot-x", "rot+y", "rot-y", "rot+z", "rot-z",
    "trans+x", "trans-x", "trans+y", "trans-y", "trans+z", "trans-z",
    "stop",
)
NUM_ACTIONS = len(ACTION_NAMES)  # 13
NUM_MOVES = 12
STOP = 12
ROTATION_ACTIONS = tuple(range(0, 6))
TRANSLATION_ACTIONS = tuple(range(6, 12))
CHAMFER_MODES = ("target-to-source", "two-sided")

# action a (0-11) -> (axis index, sign): +x, -x, +y, -y, +z, -z
_AXES = np.eye(3)
_SIGNS = np.array([1.0, -1.0] * 3)
_AXIS_OF = np.repeat(np.arange(3), 2)

NO_MOVE = 6
"""what :func:`head_labels` gives a kind of move (rotation or translation) none of whose six moves gets closer."""


@dataclass(frozen=True)
class MagnitudeSchedule:
    """Step magnitudes per level, coarse first.

    rotation_deg: rotation step (degrees) of each level.
    translation_frac: translation step of each level as a fraction of the object diagonal.
    The default (halving each level, 8 levels) closes a 30 degree / 5 % of diagonal error in a few
    dozen steps and ends with 0.125 degree / 0.02 % steps, fine enough for sub-degree accuracy.
    """

    rotation_deg: tuple[float, ...] = (16.0, 8.0, 4.0, 2.0, 1.0, 0.5, 0.25, 0.125)
    translation_frac: tuple[float, ...] = (0.032, 0.016, 0.008, 0.004, 0.002, 0.001, 0.0005, 0.00025)

    def __post_init__(self) -> None:
        if len(self.rotation_deg) != len(self.translation_frac) or not self.rotation_deg:
            raise ConfigError(
                "MagnitudeSchedule: expected equally long, non-empty rotation_deg and translation_frac, "
                f"got {len(self.rotation_deg)} and {len(self.translation_frac)}")
        for name, values in (("rotation_deg", self.rotation_deg), ("translation_frac", self.translation_frac)):
            if not all(np.isfinite(v) and v > 0 for v in values):
                raise ConfigError(f"MagnitudeSchedule.{name}: expected positive finite values, got {values}")

    @property
    def num_levels(self) -> int:
        return len(self.rotation_deg)

    def scaled(self, diagonal: float) -> "StepSizes":
        """Step sizes in radians and metres for an object of bounding-box ``diagonal`` metres."""
        if not (np.isfinite(diagonal) and diagonal > 0):
            raise ConfigError(f"diagonal: expected a positive object size in metres, got {diagonal}")
        return StepSizes(np.radians(np.asarray(self.rotation_deg, dtype=float)),
                         np.asarray(self.translation_frac, dtype=float) * float(diagonal), float(diagonal))


@lru_cache(maxsize=64)
def _action_rotations(rotation_rad: tuple[float, ...]) -> np.ndarray:
    """(L, 6, 3, 3) rotations of actions 0-5 at every level, read-only; the same schedule's are
    computed once per process (every registration scales one)."""
    angles = np.array(rotation_rad)[:, None] * _SIGNS[None, :]
    rot = np.stack([axis_angle_matrix(_AXES[_AXIS_OF[a]], angles[:, a]) for a in range(6)], axis=1)
    rot.setflags(write=False)
    return rot


@dataclass(frozen=True)
class StepSizes:
    """A :class:`MagnitudeSchedule` in SI units for one object: rotation_rad (L,), translation_m (L,),
    and the diagonal (metres) they were scaled with. Holds the precomputed rotation blocks."""

    rotation_rad: np.ndarray
    translation_m: np.ndarray
    diagonal: float
    _rotations: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_rotations", _action_rotations(tuple(np.asarray(self.rotation_rad, dtype=float).tolist())))

    @property
    def num_levels(self) -> int:
        return len(self.rotation_rad)

    @property
    def finest(self) -> int:
        return self.num_levels - 1


@dataclass(frozen=True)
class RegistrationState:
    """Where an episode stands: the estimate ``target_T_source`` (4x4, camera_T_source), the
    magnitude ``level`` (0 = coarsest), the number of actions taken ``step``, and ``done`` (stop taken
    at the finest level)."""

    target_T_source: np.ndarray
    level: int = 0
    step: int = 0
    done: bool = False

    def __repr__(self) -> str:
        return (f"RegistrationState(level={self.level}, step={self.step}, done={self.done}, "
                f"t={np.round(self.target_T_source[:3, 3], 4).tolist()})")


def check_action(action) -> int:
    """``action`` as an int, if it is one of the 12 moves or stop (an int, a numpy integer or a 0-d
    integer array, as ``action_space.sample()`` and vector environments give); ConfigError otherwise
    (a float, even 3.0, which ``action_space.contains`` refuses too; a bool; None; a string)."""
    value = action.item() if isinstance(action, np.ndarray) and action.ndim == 0 and action.dtype.kind in "iu" else action
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not 0 <= value < NUM_ACTIONS:
        raise ConfigError(f"action: expected an integer in [0, {NUM_ACTIONS}), got {action!r}")
    return int(value)


def _check_level(level: int, steps: StepSizes) -> int:
    if not 0 <= int(level) < steps.num_levels:
        raise ConfigError(f"level: expected an integer in [0, {steps.num_levels}), got {level!r}")
    return int(level)


def action_delta(action: int, level: int, steps: StepSizes, pivot: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame delta (4x4) of one action: ``new target_T_source = delta @ target_T_source``.

    Rotations turn about ``pivot`` (camera-frame point, metres; origin when None); stop is identity.
    """
    a, level = check_action(action), _check_level(level, steps)
    delta = np.eye(4)
    if a < 6:
        rot = steps._rotations[level, a]
        p = np.zeros(3) if pivot is None else np.asarray(pivot, dtype=float)
        delta[:3, :3] = rot
        delta[:3, 3] = p - rot @ p
    elif a < 12:
        delta[:3, 3] = _AXES[_AXIS_OF[a - 6]] * _SIGNS[a - 6] * steps.translation_m[level]
    return delta


def candidate_poses(target_T_source: np.ndarray, level: int, steps: StepSizes,
                    pivot_source: np.ndarray) -> np.ndarray:
    """The 12 poses (12, 4, 4) reached from ``target_T_source`` by actions 0-11 at ``level``.

    ``pivot_source`` is the rotation centre in the source frame (usually the source centroid).
    """
    level = _check_level(level, steps)
    rotation, translation = target_T_source[:3, :3], target_T_source[:3, 3]
    centre = rotation @ pivot_source + translation  # moved source centroid, camera frame
    out = np.broadcast_to(target_T_source, (NUM_MOVES, 4, 4)).copy()
    rot = steps._rotations[level]  # (6, 3, 3)
    out[:6, :3, :3] = rot @ rotation
    out[:6, :3, 3] = centre - np.einsum("kij,j->ki", rot, centre - translation)
    out[6:, :3, 3] = translation + (_AXES[_AXIS_OF] * _SIGNS[:, None]) * steps.translation_m[level]
    return out


def apply_action(state: RegistrationState, action: int, steps: StepSizes,
                 pivot_source: np.ndarray) -> RegistrationState:
    """The state after ``action``: a move changes the pose; stop refines the level, or ends the
    episode at the finest level. The step counter counts every action."""
    a = check_action(action)
    if state.done:
        raise ConfigError("apply_action: the episode is over (stop was taken at the finest level)")
    if a == STOP:
        if state.level >= steps.finest:
            return replace(state, step=state.step + 1, done=True)
        return replace(state, level=state.level + 1, step=state.step + 1)
    pose = _move(state.target_T_source, a, state.level, steps, pivot_source)
    return replace(state, target_T_source=pose, step=state.step + 1)


def apply_actions(state: RegistrationState, actions, steps: StepSizes, pivot_source: np.ndarray) -> RegistrationState:
    """The state after ``actions`` taken in turn: one policy step of the paper's trajectory, a
    rotation and / or a translation move (``[STOP]`` for neither)."""
    for action in actions:
        state = apply_action(state, action, steps, pivot_source)
    return state


def _move(target_T_source: np.ndarray, action: int, level: int, steps: StepSizes, pivot_source: np.ndarray) -> np.ndarray:
    """``candidate_poses(...)[action]`` computed alone, with the same arithmetic (bit-identical, tested)."""
    level = _check_level(level, steps)
    rotation, translation = target_T_source[:3, :3], target_T_source[:3, 3]
    out = np.array(target_T_source)  # a copy of the same dtype, as candidate_poses makes
    if action < 6:
        centre = rotation @ pivot_source + translation
        rot = steps._rotations[level, action]
        out[:3, :3] = rot @ rotation
        out[:3, 3] = centre - np.einsum("ij,j->i", rot, centre - translation)
    else:
        out[:3, 3] = translation + (_AXES[_AXIS_OF[action - 6]] * _SIGNS[action - 6]) * steps.translation_m[level]
    return out


def subsample_rows(count: int, n: int, rng: np.random.Generator, replace_if_short: bool = False) -> np.ndarray:
    """The rows :func:`subsample` keeps of ``count`` points (sorted when drawn without replacement)."""
    if count > n:
        return np.sort(rng.choice(count, size=n, replace=False))
    if replace_if_short and count < n:
        return np.concatenate([np.arange(count), rng.choice(count, size=n - count, replace=True)])
    return np.arange(count)


def subsample(points: np.ndarray, n: int, rng: np.random.Generator, replace_if_short: bool = False) -> np.ndarray:
    """``n`` rows of ``points`` drawn by ``rng`` without replacement; all of them when there are at
    most ``n`` (or exactly ``n`` drawn with replacement when ``replace_if_short``)."""
    if len(points) <= n and not (replace_if_short and len(points) < n):
        return points
    return points[subsample_rows(len(points), n, rng, replace_if_short)]


class ChamferScorer:
    """Chamfer distances (metres, lower is better) of candidate poses with two fixed KD-trees.

    mode ``target-to-source`` (default): mean distance from each observed point to the moved source.
    It is minimal at the true pose even when the target sees only part of the source, which makes
    greedy descent accurate on partial clouds. ``two-sided`` adds the source-to-target mean (the
    paper's Eq. 3 form); with a partial target the unseen source points pull the minimum away from
    the truth.
    """

    def __init__(self, source: np.ndarray | NearestNeighbours, target: np.ndarray, mode: str = "target-to-source"):
        if mode not in CHAMFER_MODES:
            raise ConfigError(f"chamfer_mode: expected one of {CHAMFER_MODES}, got {mode!r}")
        # a prebuilt source tree may be passed to share it between scorers
        source_tree = source if isinstance(source, NearestNeighbours) else None
        source = source_tree.points if source_tree is not None else source
        for name, cloud in (("source", source), ("target", target)):
            arr = np.asarray(cloud)
            if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0 or not np.all(np.isfinite(arr)):
                raise RegistrationError(f"{name}: expected a non-empty finite (N, 3) point array, got shape {arr.shape}")
        self.mode = mode
        self.source_tree = source_tree or NearestNeighbours(np.asarray(source, dtype=float))
        self.target_tree = NearestNeighbours(np.asarray(target, dtype=float))

    def __call__(self, target_T_source: np.ndarray) -> np.ndarray | float:
        """Chamfer of one pose (4, 4) -> float, or of K poses (K, 4, 4) -> (K,) with one stacked query."""
        poses = np.asarray(target_T_source, dtype=float)
        if poses.ndim == 2:
            return float(batched_chamfer(self.source_tree, self.target_tree, poses[None], self.mode)[0])
        return batched_chamfer(self.source_tree, self.target_tree, poses, self.mode)

    def __repr__(self) -> str:
        return (f"ChamferScorer(mode={self.mode!r}, source={len(self.source_tree.points)}, "
                f"target={len(self.target_tree.points)})")


def pose_distance(poses: np.ndarray, true_pose: np.ndarray, points: np.ndarray) -> np.ndarray | float:
    """Mean displacement (metres) of ``points`` (source frame) between ``poses`` ((4,4) or (K,4,4))
    and ``true_pose``: one number that weighs rotation and translation errors by the object's size."""
    poses = np.asarray(poses, dtype=float)
    single = poses.ndim == 2
    poses = poses.reshape(-1, 4, 4)
    diff = poses - np.asarray(true_pose, dtype=float)[None]
    disp = np.einsum("kij,nj->kni", diff[:, :3, :3], points) + diff[:, None, :3, 3]
    out = np.linalg.norm(disp, axis=-1).mean(axis=-1)
    return float(out[0]) if single else out


def check_pose(pose: np.ndarray, name: str) -> np.ndarray:
    """A rigid 4x4 float64 pose, or RegistrationError (re-exported helper for the MDP users)."""
    return check_rigid(pose, name)


def encode_observation(source_points: np.ndarray, target_points: np.ndarray, state: RegistrationState,
                       diagonal: float) -> dict[str, np.ndarray | int]:
    """The MDP observation of ``state``: the source (source frame) moved by the estimate and the
    target (camera frame), both minus the target centroid and divided by the object ``diagonal``
    (float32 (N, 3) arrays), plus the ``level`` and ``step`` integers. The environment and the
    learned policy both build their inputs with this function."""
    centre = target_points.mean(axis=0)
    pose = state.target_T_source
    moved = source_points @ pose[:3, :3].T + pose[:3, 3]
    return {
        "source": ((moved - centre) / diagonal).astype(np.float32),
        "target": ((target_points - centre) / diagonal).astype(np.float32),
        "level": int(state.level),
        "step": int(state.step),
    }


# ---------------------------------------------------------------- reward (Eq. 2)
def step_reward(action: int, chamfer_before: float, chamfer_after: float, eta: float = 0.5) -> float:
    """Eq. 2: ``+eta`` when a move strictly lowers the chamfer distance, ``-eta`` otherwise and on stop."""
    if action == STOP:
        return -float(eta)
    return float(eta) if chamfer_after < chamfer_before else -float(eta)


class ChamferReward:
    """Eq. 2 along one episode. Holds ``chamfer``, the chamfer distance (metres, ``scorer``) of the
    current pose, from ``start`` (target_T_source) on; :meth:`step` scores one transition."""

    def __init__(self, scorer: ChamferScorer, start: np.ndarray, eta: float = 0.5):
        self.scorer, self.eta = scorer, eta
        self.chamfer = scorer(start)

    def step(self, stopped: bool, pose: np.ndarray) -> float:
        """The reward of a transition to ``pose``: after stop (``stopped``; the pose is not scored
        again) or after one or more moves (``pose`` scored, ``chamfer`` updated)."""
        if stopped:
            return step_reward(STOP, self.chamfer, self.chamfer, self.eta)
        before, self.chamfer = self.chamfer, self.scorer(pose)
        return step_reward(0, before, self.chamfer, self.eta)

    def __repr__(self) -> str:
        return f"ChamferReward(eta={self.eta}, chamfer_m={self.chamfer:.6g})"


# ---------------------------------------------------------------- one step of the MDP
def paired_actions(rotation: int, translation: int) -> list[int]:
    """The MDP actions of one policy step: a rotation head index (0-5, or :data:`NO_MOVE`) and a
    translation head index (0-5 for actions 6-11, or :data:`NO_MOVE`); both none is stop."""
    moves = [int(a) for a, none in ((rotation, rotation == NO_MOVE), (6 + int(translation), translation == NO_MOVE))
             if not none]
    return moves or [STOP]


def transition(state: RegistrationState, actions: list[int], steps: StepSizes, pivot_source: np.ndarray,
               reward: ChamferReward | None) -> tuple[RegistrationState, float]:
    """One step of the MDP: the state after ``actions`` taken in turn (one action, or a policy
    step's rotation and translation, :func:`paired_actions`) and its Eq. 2 reward (``reward``'s
    chamfer moves on; 0.0 without one)."""
    new = apply_actions(state, actions, steps, pivot_source)
    if reward is None:
        return new, 0.0
    return new, reward.step(list(actions) == [STOP], new.target_T_source)
