"""Reinforcement learning (paper 3.2): PPO fine-tuning of the imitation policy.

Rollouts sample both heads (the joint log-probability is the sum of the two heads') and step the
MDP's vector environment (:class:`artpose.mdp.RegistrationVectorEnv`, through
:func:`policies.rollout.run_episodes`); its reward is Eq. 2 on the chamfer distance
(target-to-source, :class:`artpose.actions.ChamferScorer`): +eta when a step lowers it, -eta when
it does not (a tie included) and on stop (eta 0.5). Advantages by GAE;
the loss is the clipped surrogate + value loss - entropy bonus, plus ``bc_coef`` x Eq. 1 on the
expert's labels of the visited states, so fine-tuning does not drift from the expert.
"""
from __future__ import annotations

import numpy as np
import torch

from policies.config import ReaperConfig
from policies.context import training_context
from policies.problems import Problem, perturbed_inits
from policies.rollout import RolloutSettings, run_episodes
from policies.heads import imitation_loss
from policies.imitation import batch_inputs
from policies.model import ReaperPolicy

__all__ = ["gae", "ppo_iteration"]


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns of one episode's steps (bootstrap value 0 after the last step)."""
    adv = np.zeros(len(rewards))
    last = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        next_value = 0.0 if (dones[t] or t == len(rewards) - 1) else values[t + 1]
        delta = rewards[t] + gamma * next_value - values[t]
        last = delta + gamma * lam * (0.0 if dones[t] else last)
        adv[t] = last
    return adv, adv + values


def ppo_iteration(policy: ReaperPolicy, optimizer: torch.optim.Optimizer, problems: list[Problem],
                  config: ReaperConfig, rng: np.random.Generator) -> dict[str, float]:
    """One PPO iteration: rollouts, GAE, ``rl_epochs`` passes of minibatches. Returns scalars."""
    picks = rng.integers(len(problems), size=config.rl_episodes)
    chosen = [problems[i] for i in picks]
    contexts = [training_context(p, config, rng, with_scorer=True) for p in chosen]
    inits = perturbed_inits(chosen, rng, config.init_max_angle_deg, config.init_max_translation)
    policy.eval()
    settings = RolloutSettings(config.max_steps, mode="sample", record=True, label=config.bc_coef > 0, eta=config.eta,
                               level_budget=config.level_budget if config.rl_level_budget else 0,
                               soft_temperature=config.soft_label_temperature if config.bc_coef > 0 else 0.0,
                               source_embedding=config.source_embedding)
    result = run_episodes(policy, contexts, inits, settings, rng=rng)
    records = result.records
    adv = np.zeros(len(records))
    ret = np.zeros(len(records))
    for e in range(len(contexts)):
        rows = [i for i, r in enumerate(records) if r.episode == e]
        if not rows:
            continue
        a, g = gae(np.array([records[i].reward for i in rows]), np.array([records[i].value for i in rows]),
                   np.array([records[i].done for i in rows]), config.gamma, config.gae_lambda)
        adv[rows], ret[rows] = a, g
    adv_t = torch.as_tensor((adv - adv.mean()) / (adv.std() + 1e-8), dtype=torch.float32)
    ret_t = torch.as_tensor(ret, dtype=torch.float32)
    old_logp = torch.as_tensor([r.log_prob for r in records], dtype=torch.float32)
    act_r = torch.as_tensor([r.action[0] for r in records])
    act_t = torch.as_tensor([r.action[1] for r in records])
    stats = {"rl/reward_mean": float(np.mean([r.reward for r in records])),
             "rl/episode_return": float(sum(r.reward for r in records) / len(contexts))}
    policy.train()
    losses = []
    trainable = np.array([i for i, r in enumerate(records) if not r.forced], dtype=int)
    for _ in range(config.rl_epochs):
        order = rng.permutation(trainable)  # = rng.permutation(len(records)) when nothing was forced
        for start in range(0, len(order), config.batch_size):
            mb = order[start:start + config.batch_size]
            inputs = batch_inputs([contexts[records[i].episode] for i in mb], [records[i].pose for i in mb],
                                  [records[i].level for i in mb], config)
            out = policy(*inputs)
            dist_r = torch.distributions.Categorical(logits=out.rotation_logits)
            dist_t = torch.distributions.Categorical(logits=out.translation_logits)
            logp = dist_r.log_prob(act_r[mb]) + dist_t.log_prob(act_t[mb])
            ratio = torch.exp(logp - old_logp[mb])
            surrogate = torch.min(ratio * adv_t[mb], torch.clamp(ratio, 1 - config.clip, 1 + config.clip) * adv_t[mb])
            value_loss = ((out.value - ret_t[mb]) ** 2).mean()
            entropy = (dist_r.entropy() + dist_t.entropy()).mean()
            loss = -surrogate.mean() + config.value_coef * value_loss - config.entropy_coef * entropy
            if config.bc_coef > 0:
                if records[mb[0]].soft is not None:  # soft labels (the imitation phase's Eq. 1 targets)
                    labels_r = torch.as_tensor(np.stack([records[i].soft[0] for i in mb]))
                    labels_t = torch.as_tensor(np.stack([records[i].soft[1] for i in mb]))
                else:
                    labels_r = torch.as_tensor([records[i].label[0] for i in mb])
                    labels_t = torch.as_tensor([records[i].label[1] for i in mb])
                loss = loss + config.bc_coef * imitation_loss(out.rotation_logits, out.translation_logits, labels_r,
                                                              labels_t, config.lambda_r, config.lambda_t)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
            optimizer.step()
            losses.append((loss.item(), value_loss.item(), entropy.item()))
    arr = np.array(losses)
    stats.update({"rl/loss": float(arr[:, 0].mean()), "rl/value_loss": float(arr[:, 1].mean()),
                  "rl/entropy": float(arr[:, 2].mean())})
    return stats
