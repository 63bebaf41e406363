"""Batched episodes of the policy, stepped in the MDP's vector environment
(:class:`artpose.mdp.RegistrationVectorEnv`).

An episode starts from an initial pose and, at every step, applies the rotation primitive and the
translation primitive the policy chose (both "none" = the MDP's stop, which refines the magnitude
level and, at the finest level, ends the episode). The environment holds the episodes' states and
gives their Eq. 2 rewards, terminations, level-budget stops and expert labels; this module holds
the network's side: one network call per step for all running episodes, with the source's
sampling/grouping indices and the target's embedding computed once per episode.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from artpose.actions import RegistrationState
from artpose.mdp import BatchSettings, EpisodeSpec, RegistrationVectorEnv
from policies.config import SOURCE_EMBEDDINGS
from policies.context import EpisodeContext, attach_encoder_indices, moved_sources
from policies.experts import context_expert
from policies.heads import NONE
from policies.model import PolicyOutput, ReaperPolicy
from policies.residual import residual_inputs

__all__ = ["RolloutSettings", "StepRecord", "EpisodeResult", "run_episodes", "episode_env"]


@dataclass(frozen=True)
class RolloutSettings:
    """How :func:`run_episodes` runs its episodes."""

    max_steps: int
    """policy steps per episode at most (each: up to one rotation and one translation primitive)."""
    mode: str = "greedy"
    """how actions are chosen: "greedy" (the argmax of each head) or "sample" (both heads sampled, PPO rollouts)."""
    beta: float = 0.0
    """DAgger mixing: the probability that the expert acts instead of the policy, at each step."""
    record: bool = False
    """keep a :class:`StepRecord` of every visited state."""
    label: bool = False
    """add the expert's labels to the records."""
    eta: float = 0.5
    """reward magnitude of Eq. 2 (rewards need the contexts' scorers; 0 without)."""
    keep_trajectories: bool = False
    """keep every episode's poses, the initial one and one after each move."""
    level_budget: int = 0
    """> 0: after that many moves at one level the environment takes stop (refine) instead, so an
    episode ends within levels x level_budget steps even where the network keeps moving."""
    soft_temperature: float = 0.0
    """> 0 (with ``label`` and ``record``): the expert's soft labels too
    (:meth:`artpose.expert.Expert.soft_labels`)."""
    source_embedding: str = "current"
    """what the encoder embeds the source at: "current" (the paper's state, and what the policies are
    trained on), its current pose every step; "initial", its initial pose, once per episode like the
    target, leaving what changes from step to step to the residual branch."""

    def __post_init__(self) -> None:
        if self.source_embedding not in SOURCE_EMBEDDINGS:
            raise ValueError(f"run_episodes: source_embedding: expected one of {SOURCE_EMBEDDINGS}, "
                             f"got {self.source_embedding!r}")
        if self.mode not in ("greedy", "sample"):
            raise ValueError(f"run_episodes: mode: expected 'greedy' or 'sample', got {self.mode!r}")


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
    """soft labels (7,) per head (:attr:`RolloutSettings.soft_temperature` > 0)."""
    forced: bool = False
    """the stop was the level budget's, not the policy's (its ``log_prob`` is of the overridden action)."""


@dataclass
class EpisodeResult:
    """A batch of episodes as they ended: the final states, the policy steps each took, the records
    (:attr:`RolloutSettings.record`) and the trajectories (:attr:`RolloutSettings.keep_trajectories`)."""

    final: list[RegistrationState]
    steps_taken: list[int]
    records: list[StepRecord] = field(default_factory=list)
    trajectories: list[list[np.ndarray]] | None = None


@dataclass
class _Network:
    """The network's side of a batch of episodes: the encoder indices of the sources, the targets'
    (and, embedded once, the sources') features, and one batched call per step (:meth:`act`).
    With ``step_fn`` (a :class:`policies.inference.GreedyStep`), a call at the same episodes and
    poses as its last (a stop moved only the level) reuses the source embedding (``encoded``)."""

    policy: ReaperPolicy
    contexts: list[EpisodeContext]
    source_idx: list
    target_features: torch.Tensor
    source_features: torch.Tensor | None
    step_fn: Any
    mode: str
    encoded: tuple | None = None
    """(episodes, their poses, source features) of step_fn's last encoding."""

    @classmethod
    def start(cls, policy: ReaperPolicy, contexts: list[EpisodeContext], poses: list[np.ndarray],
              source_embedding: str, step_fn, mode: str) -> "_Network":
        """Encoder indices (FPS / ball query) of every source at its initial pose and target, the
        targets' features, and with ``source_embedding="initial"`` the sources' (one batch for both)."""
        n = len(contexts)
        target = torch.from_numpy(np.stack([c.net_target for c in contexts]))
        initial = moved_sources(contexts, poses)
        source_idx, target_idx = attach_encoder_indices(policy, contexts, poses, initial, target)

        def encode(clouds, idx):  # the same features through the greedy step's encoder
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
        return cls(policy, contexts, source_idx, target_features, source_features, step_fn, mode)

    def _source_features(self, net: list[int], poses: list[np.ndarray], sel, idx) -> torch.Tensor:
        if self.source_features is not None:  # embedded once, at the initial poses
            return self.source_features[sel]
        if self.step_fn is None:
            return self.policy.encode(moved_sources([self.contexts[i] for i in net], poses), idx if idx else None)[0]
        encoded = self.encoded  # a stop leaves every pose as it was: only the level (and the residual zoom) changes
        if not (encoded is not None and encoded[0] == net and all(np.array_equal(a, b) for a, b in zip(encoded[1], poses))):
            source = moved_sources([self.contexts[i] for i in net], poses)
            encoded = self.encoded = (net, [pose.copy() for pose in poses], self.step_fn.encode(source, idx if idx else None))
        return encoded[2]

    def act(self, observation: dict[str, np.ndarray], net: list[int]):
        """One batched network call for the episodes ``net`` at the environment's ``observation``
        (their poses and levels): (rotation, translation, value, log-prob) per episode."""
        everyone = len(net) == len(self.contexts)
        sel = slice(None) if everyone else torch.as_tensor(net)
        poses = [observation["target_T_source"][i] for i in net]
        idx = self.source_idx if everyone else [(a[sel], b[sel]) for a, b in self.source_idx]
        feats = self._source_features(net, poses, sel, idx)
        policy = self.policy
        levels = torch.as_tensor(observation["level"][net])
        residual = None
        if policy.config.residual:
            residual = torch.from_numpy(np.stack([
                residual_inputs(self.contexts[i], pose, int(observation["level"][i]), policy.config.level_scale,
                                policy.coarse_radius)
                for i, pose in zip(net, poses)]))
        if self.step_fn is not None:
            rotation_logits, translation_logits = self.step_fn.heads(feats, self.target_features[sel], levels, residual)
            out = PolicyOutput(rotation_logits, translation_logits, torch.zeros(len(net)))
        else:
            out = policy.heads_from_features(feats, self.target_features[sel], levels, residual)
        if self.mode == "sample":
            dist_r = torch.distributions.Categorical(logits=out.rotation_logits)
            dist_t = torch.distributions.Categorical(logits=out.translation_logits)
            act_r, act_t = dist_r.sample(), dist_t.sample()
            logp = (dist_r.log_prob(act_r) + dist_t.log_prob(act_t)).numpy()
        else:
            act_r, act_t = out.rotation_logits.argmax(-1), out.translation_logits.argmax(-1)
            logp = np.zeros(len(net))
        return act_r.numpy(), act_t.numpy(), out.value.numpy(), logp


def episode_env(contexts: list[EpisodeContext], inits: list[np.ndarray], settings: RolloutSettings):
    """The vector environment of a batch of episodes, reset on ``contexts`` (their step sizes,
    pivots, chamfer scorers and experts) from ``inits``: (env, observation, info)."""
    labels = settings.label or settings.beta > 0
    batch = BatchSettings(settings.max_steps, settings.eta, settings.level_budget, labels,
                          settings.soft_temperature if (settings.label and settings.record) else 0.0,
                          max(c.steps.num_levels for c in contexts))
    specs = [EpisodeSpec(init, c.steps, c.pivot_source, c.scorer, context_expert(c) if labels else None)
             for c, init in zip(contexts, inits)]
    env = RegistrationVectorEnv(len(contexts), batch)
    observation, info = env.reset(options={"episodes": specs})
    return env, observation, info


@dataclass
class _Recorder:
    """What a batch of episodes keeps besides their final states: a :class:`StepRecord` of every
    visited state (``settings.record``) and the poses of every episode (``settings.keep_trajectories``)."""

    settings: RolloutSettings
    records: list[StepRecord] = field(default_factory=list)
    trajectories: list[list[np.ndarray]] | None = None

    def start(self, env: RegistrationVectorEnv) -> None:
        if self.settings.keep_trajectories:
            self.trajectories = [[s.target_T_source] for s in env.states]

    def step(self, active, before: tuple[dict, dict], actions: np.ndarray, network_out, env, step_out) -> None:
        """Keep the step of episodes ``active`` from ``before`` (observation, info) with ``actions``:
        ``network_out`` (log-probs, values) per episode, ``step_out`` the environment's step."""
        observation, info = before
        log_probs, values = network_out
        _, rewards, terminated, _, _ = step_out
        for i in active:
            forced = bool(info["forced"][i])
            action = (NONE, NONE) if forced else (int(actions[i, 0]), int(actions[i, 1]))
            if self.settings.record:
                label = tuple(int(v) for v in info["expert_label"][i]) if "expert_label" in info else None
                soft = (info["expert_soft"][i, 0], info["expert_soft"][i, 1]) if "expert_soft" in info else None
                self.records.append(StepRecord(int(i), observation["target_T_source"][i], int(observation["level"][i]),
                                               action, label, float(log_probs[i]), float(values[i]),
                                               float(rewards[i]), bool(terminated[i]), soft, forced))
            if self.trajectories is not None and action != (NONE, NONE):
                self.trajectories[i].append(env.states[i].target_T_source)


@torch.inference_mode()
def run_episodes(policy: ReaperPolicy, contexts: list[EpisodeContext], inits: list[np.ndarray],
                 settings: RolloutSettings, rng: np.random.Generator | None = None, step_fn=None) -> EpisodeResult:
    """Run one episode per context, from its initial pose in ``inits``, in lock-step batches in the
    vector environment (:func:`episode_env`).

    ``rng`` draws the DAgger mixing (sampled actions use torch's generator). ``step_fn`` (greedy
    mode without records only): a :class:`policies.inference.GreedyStep` of ``policy`` that computes
    the heads' logits of a step (no value head) and reuses the source embedding after a stop; the
    network is then skipped where the level budget forces the stop anyway.
    """
    if step_fn is not None and (settings.mode != "greedy" or settings.record):
        raise ValueError("run_episodes: step_fn is for greedy episodes without records (it has no value head)")
    env, observation, info = episode_env(contexts, inits, settings)
    network = _Network.start(policy, contexts, [s.target_T_source for s in env.states], settings.source_embedding,
                             step_fn, settings.mode)
    rng = rng or np.random.default_rng(0)
    recorder = _Recorder(settings)
    recorder.start(env)
    # greedy inference skips the network where the level budget forces the stop anyway
    skip_forced = step_fn is not None and bool(settings.level_budget) and settings.beta == 0 and not settings.label
    n = len(contexts)
    ended = np.zeros(n, dtype=bool)
    while not ended.all():
        active = [int(i) for i in np.flatnonzero(~ended)]
        net = [i for i in active if not (skip_forced and info["forced"][i])]
        actions = np.full((n, 2), NONE, dtype=np.int64)
        log_probs, values = np.zeros(n), np.zeros(n)
        if net:
            act_r, act_t, values[net], log_probs[net] = network.act(observation, net)
            actions[net, 0], actions[net, 1] = act_r, act_t
        if settings.beta > 0:  # DAgger: the expert acts instead, with probability beta
            for i in active:
                if rng.random() < settings.beta:
                    actions[i] = info["expert_label"][i]
        before = (observation, info)
        step_out = env.step(actions)
        recorder.step(active, before, actions, (log_probs, values), env, step_out)
        observation, _, terminated, truncated, info = step_out
        ended = terminated | truncated
    return EpisodeResult(env.states, [int(k) for k in env.steps_taken], recorder.records, recorder.trajectories)
