"""Imitation learning (paper 3.1), DAgger-style.

Each round rolls out episodes in the MDP's vector environment (:class:`artpose.mdp.RegistrationVectorEnv`,
through :func:`policies.rollout.run_episodes`) where the expert acts with probability ``beta`` and
the student (argmax of its heads) otherwise; every visited state is labelled by the environment's
expert (``info["expert_label"]``, ``info["expert_soft"]``), so
later rounds teach the student to recover from its own mistakes. ``beta`` starts at 1 (pure expert
trajectories) and decays by ``dagger_beta_decay`` per round. Between rounds the policy is trained
on minibatches of the labelled states with Eq. 1 (Adam, batch 32, lambda_r 0.3, lambda_t 0.7).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from policies.config import ReaperConfig
from policies.context import EpisodeContext, attach_encoder_indices, moved_sources, training_context
from policies.problems import Problem, perturbed_inits
from policies.residual import residual_inputs
from policies.rollout import RolloutSettings, run_episodes
from policies.heads import imitation_loss
from policies.model import ReaperPolicy

__all__ = ["LabelledStates", "batch_inputs", "generator_at", "round_contexts", "collect_round", "imitation_step"]

log = logging.getLogger(__name__)


@dataclass
class LabelledStates:
    """Expert-labelled states (a ring buffer): context id, pose, level, rotation/translation labels.

    Each context remembers the round that made it (:func:`collect_round`'s ``origin``), so
    :meth:`state_dict` is small (the rows, and per context its round and position) and
    :meth:`from_state` rebuilds the same contexts: a resumed run trains on the buffer an
    uninterrupted one had."""

    capacity: int
    config: ReaperConfig
    contexts: list[EpisodeContext] = field(default_factory=list)
    rows: list[tuple[int, np.ndarray, int, int, int]] = field(default_factory=list)
    origins: list[tuple[int, int] | None] = field(default_factory=list)
    """per context: (index into ``rounds``, position in that round), None when added without an origin."""
    rounds: list[dict] = field(default_factory=list)

    def add_episodes(self, contexts: list[EpisodeContext], records, origin: dict | None = None) -> None:
        offset = len(self.contexts)
        self.contexts.extend(contexts)
        if origin is None:
            self.origins.extend([None] * len(contexts))
        else:
            self.rounds.append(origin)
            self.origins.extend((len(self.rounds) - 1, j) for j in range(len(contexts)))
        for r in records:  # soft labels (arrays) replace the hard ones when the records have them
            a, b = r.soft if r.soft is not None else r.label
            self.rows.append((offset + r.episode, r.pose, r.level, a, b))
        if len(self.rows) > self.capacity:
            self.rows = self.rows[-self.capacity:]
            used = {row[0] for row in self.rows}
            keep = min(used)
            # contexts before the oldest used one are no longer referenced; drop them, shift ids
            self.contexts = self.contexts[keep:]
            self.origins = self.origins[keep:]
            self.rows = [(c - keep, p, lv, a, b) for c, p, lv, a, b in self.rows]

    def __len__(self) -> int:
        return len(self.rows)

    def state_dict(self) -> dict | None:
        """The buffer as tensors and plain values (a checkpoint's ``extra``), or None when a context
        was added without its round's origin (it could not be rebuilt)."""
        if not self.rows or any(o is None for o in self.origins):
            return None
        used = sorted({k for k, _ in self.origins})
        renumber = {k: i for i, k in enumerate(used)}
        columns = list(zip(*self.rows))
        return {"rounds": [self.rounds[k] for k in used],
                "origins": torch.tensor([(renumber[k], j) for k, j in self.origins], dtype=torch.int64),
                "context": torch.tensor(columns[0], dtype=torch.int64),
                "pose": torch.from_numpy(np.stack(columns[1])),
                "level": torch.tensor(columns[2], dtype=torch.int64),
                "label_r": torch.from_numpy(np.stack(columns[3])),
                "label_t": torch.from_numpy(np.stack(columns[4]))}

    @classmethod
    def from_state(cls, state: dict, capacity: int, config: ReaperConfig, policy: ReaperPolicy,
                   problems: list[Problem]) -> "LabelledStates":
        """The buffer :meth:`state_dict` described, its contexts made again from their rounds'
        generator states (``problems`` and ``config`` must be those of the run that wrote it)."""
        buffer = cls(capacity, config, rounds=list(state["rounds"]))
        made = []
        for origin in buffer.rounds:
            contexts, inits = round_contexts(problems, config, generator_at(origin["rng"]), origin["episodes"])
            attach_encoder_indices(policy, contexts, inits)
            made.append(contexts)
        buffer.origins = [(int(k), int(j)) for k, j in state["origins"].tolist()]
        buffer.contexts = [made[k][j] for k, j in buffer.origins]
        buffer.rows = list(zip(state["context"].tolist(), list(state["pose"].numpy()), state["level"].tolist(),
                               list(state["label_r"].numpy()), list(state["label_t"].numpy())))
        return buffer

    def sample(self, batch_size: int, rng: np.random.Generator):
        picks = rng.integers(len(self.rows), size=batch_size)
        rows = [self.rows[i] for i in picks]
        contexts = [self.contexts[r[0]] for r in rows]
        inputs = batch_inputs(contexts, [r[1] for r in rows], [r[2] for r in rows], self.config)
        labels_r = torch.as_tensor(np.stack([r[3] for r in rows]))  # (B,) class ids or (B, 7) soft labels
        labels_t = torch.as_tensor(np.stack([r[4] for r in rows]))
        return inputs, labels_r, labels_t


def batch_inputs(contexts: list[EpisodeContext], poses: list[np.ndarray], levels: list[int], config: ReaperConfig):
    """Network inputs (source (B,N,3), target (B,N,3), level (B,), residual (B,M+1,13) or None,
    source / target encoder indices or None) of states given by context + pose + level."""
    embedded_at = poses
    if config.source_embedding == "initial":  # the source as the episode embedded it, once at its start
        if any(c.initial_pose is None for c in contexts):
            raise ValueError("batch_inputs: source_embedding='initial' needs the contexts' initial poses "
                             "(attach_encoder_indices sets them)")
        embedded_at = [c.initial_pose for c in contexts]
    source = moved_sources(contexts, embedded_at)
    target = np.stack([c.net_target for c in contexts])
    residual = None
    if config.residual:
        residual = torch.from_numpy(np.stack([residual_inputs(c, p, lv, config.level_scale, config.sa_radius[0])
                                              for c, p, lv in zip(contexts, poses, levels)]))
    source_idx = target_idx = None
    if all(c.source_idx for c in contexts) and all(c.target_idx for c in contexts):
        source_idx = [tuple(torch.cat([c.source_idx[k][j] for c in contexts]) for j in range(2))
                      for k in range(len(contexts[0].source_idx))]
        target_idx = [tuple(torch.cat([c.target_idx[k][j] for c in contexts]) for j in range(2))
                      for k in range(len(contexts[0].target_idx))]
    return (source, torch.from_numpy(target), torch.as_tensor(levels), residual,
            source_idx, target_idx)


def generator_at(state: dict) -> np.random.Generator:
    """A numpy generator in the saved ``bit_generator.state`` (of a PCG64, what default_rng makes)."""
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = state
    return rng


def round_contexts(problems: list[Problem], config: ReaperConfig, rng: np.random.Generator,
                   num_episodes: int) -> tuple[list[EpisodeContext], list[np.ndarray]]:
    """A round's episodes before any is run: random problems, their contexts and initial poses."""
    picks = rng.integers(len(problems), size=num_episodes)
    chosen = [problems[i] for i in picks]
    contexts = [training_context(p, config, rng) for p in chosen]
    return contexts, perturbed_inits(chosen, rng, config.init_max_angle_deg, config.init_max_translation)


def collect_round(policy: ReaperPolicy, problems: list[Problem], config: ReaperConfig, beta: float,
                  rng: np.random.Generator, num_episodes: int):
    """Roll out ``num_episodes`` DAgger episodes on random problems; returns (contexts, records,
    origin), origin = the generator's state before the round and the episode count, from which
    :func:`round_contexts` makes the same contexts again (:meth:`LabelledStates.from_state`)."""
    origin = {"rng": rng.bit_generator.state, "episodes": int(num_episodes)}
    contexts, inits = round_contexts(problems, config, rng, num_episodes)
    policy.eval()
    settings = RolloutSettings(config.max_steps, beta=beta, record=True, label=True,
                               soft_temperature=config.soft_label_temperature,
                               level_budget=config.level_budget if config.dagger_level_budget else 0,
                               source_embedding=config.source_embedding)
    result = run_episodes(policy, contexts, inits, settings, rng=rng)
    return contexts, result.records, origin


def imitation_step(policy: ReaperPolicy, optimizer: torch.optim.Optimizer, buffer: LabelledStates,
                   config: ReaperConfig, rng: np.random.Generator) -> dict[str, float]:
    """One Adam step of Eq. 1 on a minibatch; returns namespaced scalars."""
    policy.train()
    inputs, labels_r, labels_t = buffer.sample(config.batch_size, rng)
    out = policy(*inputs)
    loss = imitation_loss(out.rotation_logits, out.translation_logits, labels_r, labels_t,
                          config.lambda_r, config.lambda_t)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        hard_r = labels_r.argmax(-1) if labels_r.ndim == 2 else labels_r
        hard_t = labels_t.argmax(-1) if labels_t.ndim == 2 else labels_t
        acc_r = (out.rotation_logits.argmax(-1) == hard_r).float().mean().item()
        acc_t = (out.translation_logits.argmax(-1) == hard_t).float().mean().item()
    return {"imitation/loss": float(loss.item()), "imitation/acc_rotation": acc_r, "imitation/acc_translation": acc_t}
