"""The registration MDP as a vector environment: a batch of episodes whose step is the learned
policy's (a rotation and / or a translation, one Eq. 2 reward per step), in which the policy trains
and runs. Its caller prepares each episode (:class:`EpisodeSpec`); the environment draws no random
numbers. Re-exported by :mod:`artpose.mdp`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from artpose.actions import (
    NO_MOVE, STOP, ChamferReward, ChamferScorer, MagnitudeSchedule, RegistrationState, StepSizes, paired_actions,
    transition,
)
from artpose.errors import ConfigError
from artpose.expert import Expert

__all__ = ["EpisodeSpec", "BatchSettings", "RegistrationVectorEnv"]


@dataclass
class EpisodeSpec:
    """One episode of a :class:`RegistrationVectorEnv`, as its caller prepared it: the start
    ``init_target_T_source`` (camera_T_source, 4x4), the problem's step sizes and rotation pivot
    (source frame, metres), the chamfer ``scorer`` of its Eq. 2 rewards (None: rewards 0) and the
    ``expert`` that labels its states (None: no labels)."""

    init_target_T_source: np.ndarray
    steps: StepSizes
    pivot_source: np.ndarray
    scorer: ChamferScorer | None = None
    expert: Expert | None = None


@dataclass(frozen=True)
class BatchSettings:
    """How a :class:`RegistrationVectorEnv` runs its episodes."""

    max_steps: int = 40
    """steps (each a rotation and / or a translation) per episode at most: truncation."""
    eta: float = 0.5
    """reward magnitude of Eq. 2."""
    level_budget: int = 0
    """> 0: after that many steps at one level the next step is stop (refine), whatever the action,
    so an episode ends within levels x level_budget steps."""
    labels: bool = False
    """``info`` carries the expert's labels of every running episode's state (every episode needs an expert)."""
    soft_temperature: float = 0.0
    """> 0 (with ``labels``): the expert's soft labels too (:meth:`artpose.expert.Expert.soft_labels`)."""
    num_levels: int = MagnitudeSchedule().num_levels
    """magnitude levels of the episodes' step sizes at most (the observation's ``level`` range)."""

    def __post_init__(self) -> None:
        if self.max_steps < 1 or self.num_levels < 1 or self.level_budget < 0:
            raise ConfigError(f"BatchSettings: expected max_steps >= 1, num_levels >= 1, level_budget >= 0, got "
                              f"{self.max_steps}, {self.num_levels}, {self.level_budget}")
        if not (np.isfinite(self.eta) and self.eta >= 0 and np.isfinite(self.soft_temperature)
                and self.soft_temperature >= 0):
            raise ConfigError(f"BatchSettings: expected eta >= 0 and soft_temperature >= 0, got {self.eta}, "
                              f"{self.soft_temperature}")


class RegistrationVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` registration episodes stepped together, one step of each per call: the MDP of
    :class:`RegistrationEnv` (the same transitions, Eq. 2 reward, termination and expert, from
    :mod:`artpose.actions`) with the learned policy's action, the paper's trajectory step (R_i, t_i).

    ``reset(options={"episodes": [EpisodeSpec, ...]})`` starts one episode per spec; the caller
    prepares them (clouds, scorer, pivot, step sizes, expert, start), so the environment draws no
    random numbers.

    Action (num_envs, 2) int: per episode a rotation head index (0-5: actions 0-5; 6: none) and a
    translation head index (0-5: actions 6-11; 6: none), taken in that order; both none is stop.
    Reward: Eq. 2 on the pose after the step (0 for episodes without a scorer).
    Observation (Dict of batched arrays): ``target_T_source`` (num_envs, 4, 4) float64, ``level`` and
    ``step`` (the steps taken) (num_envs,) int64. The clouds stay fixed through an episode (its
    spec holds them), so the pose carries what changes; an agent computes its point inputs from it.
    ``info``: ``forced`` (num_envs,) bool, the level budget makes the next step a stop; with labels
    ``expert_label`` (num_envs, 2) int64, the expert's head labels of the current states (-1 for
    ended episodes), and with soft labels ``expert_soft`` (num_envs, 2, 7) float32.
    An episode ends when stop is taken at the finest level (terminated) or after ``max_steps``
    steps (truncated) and then stays as it ended: its actions are ignored, its rewards are 0. There
    is no autoreset: a new batch starts with ``reset``.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.DISABLED, "render_modes": []}

    def __init__(self, num_envs: int, settings: BatchSettings = BatchSettings()):
        if int(num_envs) < 1:
            raise ConfigError(f"num_envs: expected a positive number of episodes, got {num_envs}")
        self.num_envs, self.settings = int(num_envs), settings
        self.episodes: list[EpisodeSpec] = []
        self.states: list[RegistrationState] = []
        """the episodes' states (:class:`RegistrationState`; its ``step`` counts MDP actions)."""
        self._rewards: list[ChamferReward | None] = []
        n = self.num_envs
        self.steps_taken, self.moves_at_level = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        self.terminated, self.truncated = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        episodes = list((options or {}).get("episodes", ()))
        if len(episodes) != self.num_envs or not all(isinstance(e, EpisodeSpec) for e in episodes):
            raise ConfigError(f"reset: expected options['episodes'], {self.num_envs} EpisodeSpec, got {len(episodes)}")
        if self.settings.labels and any(e.expert is None for e in episodes):
            raise ConfigError("reset: BatchSettings.labels needs an expert in every EpisodeSpec")
        if any(e.steps.num_levels > self.settings.num_levels for e in episodes):
            raise ConfigError(f"reset: expected step sizes of at most {self.settings.num_levels} levels "
                              "(BatchSettings.num_levels)")
        self.episodes = episodes
        self.states = [RegistrationState(np.asarray(e.init_target_T_source, dtype=float).copy()) for e in episodes]
        self._rewards = [ChamferReward(e.scorer, s.target_T_source, self.settings.eta) if e.scorer is not None else None
                         for e, s in zip(episodes, self.states)]
        for counter in (self.steps_taken, self.moves_at_level, self.terminated, self.truncated):
            counter[:] = 0
        return self._observation(), self._info()

    def step(self, actions):
        if not self.episodes:
            raise ConfigError("step: expected reset() before step()")
        actions = np.asarray(actions)
        pairs = actions.tolist()  # plain ints: faster to read one by one than numpy scalars
        if actions.shape != (self.num_envs, 2) or actions.dtype.kind not in "iu" \
                or not all(0 <= a <= NO_MOVE for pair in pairs for a in pair):
            raise ConfigError(f"actions: expected ({self.num_envs}, 2) integers in [0, {NO_MOVE}], got "
                              f"{actions.dtype} {actions.shape}")
        rewards, forced = np.zeros(self.num_envs), self._forced()
        for i in np.flatnonzero(~(self.terminated | self.truncated)):
            episode, state = self.episodes[i], self.states[i]
            taken = [STOP] if forced[i] else paired_actions(*pairs[i])
            new, rewards[i] = transition(state, taken, episode.steps, episode.pivot_source, self._rewards[i])
            self.moves_at_level[i] = 0 if new.level != state.level else self.moves_at_level[i] + 1
            self.states[i] = new
            self.steps_taken[i] += 1
            self.terminated[i] = new.done
            self.truncated[i] = not new.done and self.steps_taken[i] >= self.settings.max_steps
        return self._observation(), rewards, self.terminated.copy(), self.truncated.copy(), self._info()

    # the spaces are made on first use: a batch of a registration's few episodes seldom asks for them
    @cached_property
    def single_action_space(self) -> spaces.MultiDiscrete:
        return spaces.MultiDiscrete([NO_MOVE + 1, NO_MOVE + 1])

    @cached_property
    def action_space(self) -> spaces.Space:
        return gym.vector.utils.batch_space(self.single_action_space, self.num_envs)

    @cached_property
    def single_observation_space(self) -> spaces.Dict:
        return spaces.Dict({
            "target_T_source": spaces.Box(-np.inf, np.inf, shape=(4, 4), dtype=np.float64),
            "level": spaces.Discrete(self.settings.num_levels),
            "step": spaces.Discrete(self.settings.max_steps + 1),
        })

    @cached_property
    def observation_space(self) -> spaces.Space:
        return gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)

    def _forced(self) -> np.ndarray:
        budget = self.settings.level_budget
        if not budget:
            return np.zeros(self.num_envs, dtype=bool)
        return self.moves_at_level >= budget

    def _observation(self) -> dict[str, np.ndarray]:
        return {"target_T_source": np.stack([s.target_T_source for s in self.states]),
                "level": np.array([s.level for s in self.states], dtype=np.int64),
                "step": self.steps_taken.copy()}

    def _info(self) -> dict[str, np.ndarray]:
        running = np.flatnonzero(~(self.terminated | self.truncated))
        info = {"forced": self._forced() & ~(self.terminated | self.truncated)}
        if self.settings.labels:
            labels = np.full((self.num_envs, 2), -1, dtype=np.int64)
            for i in running:
                labels[i] = self.episodes[i].expert.labels(self.states[i])
            info["expert_label"] = labels
            if self.settings.soft_temperature > 0:
                soft = np.zeros((self.num_envs, 2, NO_MOVE + 1), dtype=np.float32)
                for i in running:
                    soft[i] = self.episodes[i].expert.soft_labels(self.states[i], self.settings.soft_temperature)
                info["expert_soft"] = soft
        return info
